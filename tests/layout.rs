//! The house rules that the compiler does not check, read from the sources: no module of any
//! crate reaches, through `crate::` or `super::` paths, back to a module that reaches it (no
//! circles between files), ISA-specific code lives in the kernels crate only, with the CPU
//! detected in one place (`crates/kernels/src/cpu.rs`), and no function of the registration
//! pipeline runs over 80 lines.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// Every crate's `src` folder.
fn crate_sources() -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root().join("crates"))
        .unwrap()
        .map(|e| e.unwrap().path().join("src"))
        .filter(|p| p.is_dir())
        .collect();
    dirs.push(root().join("python/src"));
    dirs.sort();
    dirs
}

/// The module path of a file under `src` (`a/b.rs` and `a/b/mod.rs`: `a::b`; `lib.rs`: ``).
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib" | "main")) {
        parts.pop();
    }
    parts.join("::")
}

/// The identifiers-and-`::` path that starts at byte `at` of `text`.
fn path_at(text: &str, at: usize) -> &str {
    let tail = &text[at..];
    let end = tail
        .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == ':'))
        .unwrap_or(tail.len());
    tail[..end].trim_end_matches(':')
}

/// The edges `module -> module` of one crate, from its `crate::` and `super::` paths.
fn edges(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeMap<String, PathBuf> = files.iter().map(|f| (module_of(src, f), f.clone())).collect();
    // The longest module that is a prefix of a path.
    let resolve = |path: &str| -> Option<String> {
        let segs: Vec<&str> = path.split("::").filter(|s| !s.is_empty()).collect();
        (1..=segs.len())
            .rev()
            .map(|n| segs[..n].join("::"))
            .find(|m| modules.contains_key(m))
    };
    let mut graph = BTreeMap::new();
    for (module, file) in &modules {
        let text = std::fs::read_to_string(file).unwrap();
        let parent = module.rsplit_once("::").map_or("", |(p, _)| p);
        let mut out = BTreeSet::new();
        for (at, _) in text.match_indices("crate::") {
            if let Some(t) = resolve(path_at(&text, at + "crate::".len())) {
                out.insert(t);
            }
        }
        for (at, _) in text.match_indices("super::") {
            let p = path_at(&text, at + "super::".len());
            if p.starts_with("super") {
                continue; // two floors up: the parent's parent, never a sibling's child
            }
            let full = if parent.is_empty() {
                p.to_string()
            } else {
                format!("{parent}::{p}")
            };
            if let Some(t) = resolve(&full) {
                out.insert(t);
            }
        }
        // A module's own children and ancestors are not circles of files.
        out.retain(|t| t != module && !module.starts_with(&format!("{t}::")) && !t.starts_with(&format!("{module}::")));
        graph.insert(module.clone(), out);
    }
    graph
}

/// The strongly connected components of more than one module (Tarjan).
fn circles(graph: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    struct State<'a> {
        graph: &'a BTreeMap<String, BTreeSet<String>>,
        index: BTreeMap<&'a str, usize>,
        low: BTreeMap<&'a str, usize>,
        stack: Vec<&'a str>,
        on: BTreeSet<&'a str>,
        found: Vec<Vec<String>>,
    }
    fn visit<'a>(s: &mut State<'a>, v: &'a str) {
        let i = s.index.len();
        s.index.insert(v, i);
        s.low.insert(v, i);
        s.stack.push(v);
        s.on.insert(v);
        for w in &s.graph[v] {
            let w = w.as_str();
            if !s.index.contains_key(w) {
                visit(s, w);
                let lw = s.low[w];
                let lv = s.low.get_mut(v).unwrap();
                *lv = (*lv).min(lw);
            } else if s.on.contains(w) {
                let iw = s.index[w];
                let lv = s.low.get_mut(v).unwrap();
                *lv = (*lv).min(iw);
            }
        }
        if s.low[v] == s.index[v] {
            let mut component = Vec::new();
            while let Some(w) = s.stack.pop() {
                s.on.remove(w);
                component.push(w.to_string());
                if w == v {
                    break;
                }
            }
            if component.len() > 1 {
                component.sort();
                s.found.push(component);
            }
        }
    }
    let mut s = State {
        graph,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on: BTreeSet::new(),
        found: Vec::new(),
    };
    for v in graph.keys() {
        if !s.index.contains_key(v.as_str()) {
            visit(&mut s, v);
        }
    }
    s.found
}

#[test]
fn no_crate_has_a_circle_between_its_files() {
    let mut found = Vec::new();
    for src in crate_sources() {
        let graph = edges(&src);
        assert!(!graph.is_empty(), "{}: no modules read", src.display());
        for c in circles(&graph) {
            found.push(format!("{}: {}", src.display(), c.join(" <-> ")));
        }
    }
    assert!(found.is_empty(), "circles:\n{}", found.join("\n"));
    // The check sees a circle where there is one.
    let mut toy = BTreeMap::new();
    toy.insert("a".to_string(), BTreeSet::from(["b".to_string()]));
    toy.insert("b".to_string(), BTreeSet::from(["a".to_string()]));
    toy.insert("c".to_string(), BTreeSet::from(["a".to_string()]));
    assert_eq!(circles(&toy), vec![vec!["a".to_string(), "b".to_string()]]);
}

#[test]
fn isa_specific_code_lives_in_the_kernels_crate_and_detection_in_cpu_rs() {
    let kernels = root().join("crates/kernels/src");
    let cpu = kernels.join("cpu.rs");
    let mut offenders = Vec::new();
    let mut arch_files = 0;
    for src in crate_sources() {
        let mut files = Vec::new();
        rust_files(&src, &mut files);
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            let arch = text.contains("std::arch") || text.contains("core::arch");
            if arch && !f.starts_with(&kernels) {
                offenders.push(format!("{}: std::arch outside the kernels crate", f.display()));
            }
            arch_files += arch as usize;
            if text.contains(concat!("is_x86_feature", "_detected")) && f != cpu {
                offenders.push(format!(
                    "{}: detects the CPU itself (ask superreg_kernels::cpu)",
                    f.display()
                ));
            }
        }
    }
    assert!(offenders.is_empty(), "{}", offenders.join("\n"));
    assert!(arch_files >= 5, "the kernels' ISA files were not found ({arch_files})");
}

/// The functions of rustfmt-formatted `text` (its code before `#[cfg(test)]`), each as its
/// name and its length in lines, from `fn` to the closing brace at the same indentation.
fn function_lengths(text: &str) -> Vec<(String, usize)> {
    let lines: Vec<&str> = text.lines().take_while(|l| !l.starts_with("#[cfg(test)]")).collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i];
        let indent = line.len() - line.trim_start().len();
        let head = line.trim_start();
        let head = ["pub(crate) ", "pub(super) ", "pub "]
            .iter()
            .find_map(|p| head.strip_prefix(p))
            .unwrap_or(head);
        if let Some(rest) = head.strip_prefix("fn ") {
            let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            let close = format!("{}}}", " ".repeat(indent));
            // A declaration without a body (a trait's), or a body on the same line.
            let end = if line.trim_end().ends_with(';') || line.trim_end().ends_with('}') {
                Some(i)
            } else {
                (i..lines.len()).find(|&j| lines[j].trim_end() == close)
            };
            if let Some(end) = end {
                out.push((name, end - i + 1));
                i = end;
            }
        }
        i += 1;
    }
    out
}

/// No function of the registration pipeline runs over 80 lines: each is a stage with one job.
#[test]
fn no_pipeline_function_is_over_80_lines() {
    let mut files = Vec::new();
    rust_files(&root().join("crates/pipeline/src"), &mut files);
    let mut long = Vec::new();
    let mut seen = 0;
    for f in files {
        for (name, n) in function_lengths(&std::fs::read_to_string(&f).unwrap()) {
            seen += 1;
            if n > 80 {
                long.push(format!("{}: {name}, {n} lines", f.display()));
            }
        }
    }
    assert!(seen > 50, "only {seen} functions read");
    assert!(long.is_empty(), "functions over 80 lines:\n{}", long.join("\n"));
    // The count sees a long function where there is one.
    let body: String = (0..90).map(|k| format!("    let x{k} = {k};\n")).collect();
    let text = format!("pub fn long() {{\n{body}}}\n\nfn short() {{}}\n");
    assert_eq!(
        function_lengths(&text),
        vec![("long".to_string(), 92), ("short".to_string(), 1)]
    );
}
