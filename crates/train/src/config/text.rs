//! A config as TOML text: `--set key=value` overrides, the flat `key = value` view that
//! run comparisons read, and serde's errors in a user's words.

use anyhow::{Result, bail};

/// The config's values by their dotted keys (`model.d_model`), as TOML text.
pub fn flatten(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

/// Sets `a.b.c=value` in a parsed config, creating tables on the way.
pub fn apply_override(root: &mut toml::Value, assignment: &str) -> Result<()> {
    let Some((key, raw)) = assignment.split_once('=') else {
        bail!("--set {assignment}: expected key=value");
    };
    let (key, raw) = (key.trim(), raw.trim());
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        bail!("--set {assignment}: empty key component");
    }
    let mut node = root;
    for p in &parts[..parts.len() - 1] {
        let table = node
            .as_table_mut()
            .ok_or_else(|| anyhow::anyhow!("--set {key}: `{p}` is not a table"))?;
        node = table
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()));
    }
    node.as_table_mut()
        .ok_or_else(|| anyhow::anyhow!("--set {key}: the parent is not a table"))?
        .insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

/// A serde error of a config value as a user reads it: the key first, the expected kind in
/// words (`training.epochs: expected a whole number >= 0, got string "abc"`).
pub fn plain_error(raw: &str) -> String {
    // toml ends the message with an `in `key`` line; a section read in parts
    // (`split`) puts the part's key above the section's, so the last line is the outermost.
    let mut lines: Vec<&str> = raw.trim_end().lines().collect();
    let mut keys = Vec::new();
    while let Some(k) = lines
        .last()
        .and_then(|l| l.trim().strip_prefix("in `"))
        .and_then(|l| l.strip_suffix('`'))
    {
        keys.push(k);
        lines.pop();
        while lines.last().is_some_and(|l| l.trim().is_empty()) {
            lines.pop();
        }
    }
    let key = (!keys.is_empty()).then(|| keys.join("."));
    let mut what = lines.join("\n");
    for (rust, words) in [
        ("expected usize", "expected a whole number >= 0"),
        ("expected u64", "expected a whole number >= 0"),
        ("expected u32", "expected a whole number >= 0"),
        ("expected f64", "expected a number"),
        ("expected f32", "expected a number"),
        ("expected a boolean", "expected true or false"),
    ] {
        what = what.replace(rust, words);
    }
    if let Some(rest) = what
        .strip_prefix("invalid type: ")
        .or(what.strip_prefix("invalid value: "))
        && let Some((got, expected)) = rest.split_once(", expected ")
    {
        what = format!("expected {expected}, got {got}");
    }
    match key {
        Some(k) => format!("{k}: {what}"),
        None => what,
    }
}
