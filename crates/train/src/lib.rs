//! Configs, the data-to-batch pipeline, evaluation protocols and the command-line tools of
//! superreg (`train`, `inspect`, `eval`, `bench`).

/// mimalloc, not the system allocator: the model's large temporaries (attention blocks,
/// gathered neighbourhoods) are freed and allocated again on every layer. glibc returns them to
/// the system and maps fresh zero pages for the next one; the first write to such a page is a
/// copy-on-write fault with a TLB shoot-down on every core, which was a third of a 3DMatch
/// pair's time (`BENCHMARKS.md`, "Issue 16"). mimalloc keeps and reuses the memory.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

pub mod benchmark;
pub mod checkpoint;
pub mod config;
pub mod datasets;
pub mod inspect;
pub mod loader;
pub mod logging;
pub mod pictures;
pub mod pipeline;
pub mod progress;
pub mod register;
pub mod score;
pub mod threedmatch_protocol;
pub mod trainer;
