//! The command-line flags that stand for config keys (`--matcher`, `--filter`,
//! `--precision`), shared by the binaries, a run's job and Python, so each flag means one
//! config key everywhere.

/// The values `--matcher` and `--filter` take (the config's `matcher.kind`, `matcher.filter`).
pub const MATCHERS: [&str; 3] = ["global_softmax", "dual_softmax", "sinkhorn"];
pub const FILTERS: [&str; 3] = ["top_k", "none", "ransac"];

/// `--set` values for the flags that stand for config keys.
pub fn flag_sets(
    matcher: Option<&str>,
    filter: Option<&str>,
    precision: Option<superreg_kernels::precision::Precision>,
) -> Vec<String> {
    let mut sets = Vec::new();
    sets.extend(matcher.map(|m| format!("matcher.kind=\"{m}\"")));
    sets.extend(filter.map(|f| format!("matcher.filter=\"{f}\"")));
    sets.extend(precision.map(|p| format!("model.precision=\"{}\"", p.name())));
    sets
}

/// Refuses a `--precision` this build cannot run on `device`, naming the flag.
pub fn check_precision(
    precision: Option<superreg_kernels::precision::Precision>,
    device: &burn::tensor::Device,
) -> anyhow::Result<()> {
    if let Some(p) = precision
        && !p.supported_on(device)
    {
        anyhow::bail!(
            "--precision {}: this build's `{}` backend has no such arithmetic on this machine; use f32 (on the CPU, bf16 needs AVX-512 BF16; f16 runs on GPU backends)",
            p.name(),
            superreg_model::BACKEND
        );
    }
    Ok(())
}
