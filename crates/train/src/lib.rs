//! Configs, the data-to-batch pipeline, evaluation protocols and the command-line tools of
//! superreg (`train`, `inspect`, `eval`, `bench`).

/// mimalloc, not the system allocator: the model's large temporaries (attention blocks,
/// gathered neighbourhoods) are freed and allocated again on every layer. glibc returns them to
/// the system and maps fresh zero pages for the next one; the first write to such a page is a
/// copy-on-write fault with a TLB shoot-down on every core, which was a third of a 3DMatch
/// pair's time (`BENCHMARKS.md`, "Whole network forward, one pair"). mimalloc keeps and reuses the memory.
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Tells mimalloc to keep freed memory instead of returning it to the system after 10 ms
/// (its default), for the same reason as above: a forward pass frees and reallocates tens of
/// MiB per layer, and every page handed back comes back as a zeroed page fault (`perf` gave
/// the kernel's page clearing ~16 % of a 3DMatch pair). The resident size stays at the
/// process's peak instead of shrinking between passes. `MIMALLOC_PURGE_DELAY` in the
/// environment still overrides it. Every binary calls it first; without the `mimalloc`
/// feature (the Python module) it does nothing.
pub fn keep_freed_memory() {
    #[cfg(feature = "mimalloc")]
    keep_freed_mimalloc_memory();
}

#[cfg(feature = "mimalloc")]
fn keep_freed_mimalloc_memory() {
    /// `mi_option_purge_delay` in mimalloc's `mi_option_t` (v2 and v3).
    const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets one of mimalloc's options; -1 means "never purge".
        unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, -1) };
    }
}

pub mod calibration;
pub mod checkpoint;
pub mod cli;
pub mod confidence;
pub mod config;
pub mod datasets;
pub mod fit_confidence;
pub mod fuzz;
pub mod inspect;
pub mod interrupt;
pub mod job;
pub mod loader;
pub mod logging;
pub mod map;
pub mod orientation;
pub mod pair_loop;
pub mod pictures;
pub mod pipeline;
pub mod progress;
pub mod refine;
pub mod register;
pub mod run;
pub mod score;
pub mod threedmatch_protocol;
pub mod through_register;
pub mod trainer;
