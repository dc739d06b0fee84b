//! One libFuzzer binary for every target, the one named by `SUPERREG_FUZZ_TARGET` (one build
//! serves them all): the readers of `superreg_geometry::fuzz`, and with the `train` feature the
//! checkpoint and config parsers of `superreg_train::fuzz`. Each input runs under
//! `LimitedAlloc`'s limit, so an allocation past 256 MiB beyond the input aborts as a crash.
#![no_main]

use std::sync::LazyLock;

use superreg_geometry::fuzz::{LimitedAlloc, within_limit};

#[global_allocator]
static ALLOC: LimitedAlloc = LimitedAlloc;

fn targets() -> Vec<&'static str> {
    #[allow(unused_mut)]
    let mut all = superreg_geometry::fuzz::TARGETS.to_vec();
    #[cfg(feature = "train")]
    all.extend(superreg_train::fuzz::TARGETS);
    all
}

static TARGET: LazyLock<String> = LazyLock::new(|| {
    let name = std::env::var("SUPERREG_FUZZ_TARGET").unwrap_or_default();
    assert!(targets().contains(&name.as_str()), "set SUPERREG_FUZZ_TARGET to one of {:?}", targets());
    name
});

fn run(name: &str, data: &[u8]) {
    #[cfg(feature = "train")]
    if superreg_train::fuzz::TARGETS.contains(&name) {
        return superreg_train::fuzz::run(name, data);
    }
    superreg_geometry::fuzz::run(name, data)
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let name: &str = &TARGET;
    within_limit(data.len(), &|| format!("target `{name}`"), || run(name, data))
});
