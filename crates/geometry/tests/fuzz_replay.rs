//! The readers' fuzz targets on stable: every committed regression input (`fuzz/regressions`,
//! the inputs that once broke a reader), the real files of `../shared/data`, and thousands of
//! seeded mutants of each target's seeds, under an allocator that fails the run when one input
//! makes a reader hold more than 256 MiB beyond the input's size. The coverage-guided run of the
//! same targets is `scripts/fuzz.sh`.

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use superreg_geometry::fuzz::{LimitedAlloc, TARGETS, mutate, run, seeds, within_limit};

#[global_allocator]
static ALLOC: LimitedAlloc = LimitedAlloc;

/// Runs one input under the allocation limit; names the target and input when it panics.
fn one(name: &str, data: &[u8], what: &dyn Fn() -> String) {
    let label = || format!("target `{name}`: {}", what());
    if within_limit(data.len(), &label, || std::panic::catch_unwind(|| run(name, data))).is_err() {
        let dump = std::env::temp_dir().join(format!("superreg-fuzz-{name}-{}.bin", std::process::id()));
        std::fs::write(&dump, data).unwrap();
        panic!("{} panicked (written to {})", label(), dump.display());
    }
}

fn files_in(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Real files of `../shared/data` for each target, when that folder is there.
fn shared_files(name: &str) -> Vec<PathBuf> {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    let pick = |sub: &str, ext: &str| -> Vec<PathBuf> {
        let mut out = Vec::new();
        let mut stack = vec![data.join(sub)];
        while let Some(d) = stack.pop() {
            for p in files_in(&d) {
                if p.extension().is_some_and(|e| e == ext) {
                    out.push(p);
                }
            }
            if let Ok(rd) = std::fs::read_dir(&d) {
                stack.extend(rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()));
            }
        }
        out.sort();
        out
    };
    match name {
        "kitti_bin" => pick("kitti", "bin"),
        "pth" => pick("3dmatch/fragments", "pth"),
        "off" => pick("modelnet", "off").into_iter().take(2).collect(),
        "pickle" => pick("3dmatch/metadata", "pkl"),
        "log" => pick("3dmatch/benchmarks/3DMatch", "log").into_iter().take(4).collect(),
        "info" => pick("3dmatch/benchmarks/3DMatch", "info").into_iter().take(2).collect(),
        _ => Vec::new(),
    }
}

/// Mutants a seed gets: enough to reach every reader's header checks in a few seconds.
const MUTANTS: usize = 20_000;

#[test]
fn readers_survive_regressions_real_files_and_mutants() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz");
    let mut counts = Vec::new();
    for name in TARGETS {
        let mut n = 0;
        for p in files_in(&root.join("regressions").join(name)) {
            one(name, &std::fs::read(&p).unwrap(), &|| p.display().to_string());
            n += 1;
        }
        for p in shared_files(name) {
            one(name, &std::fs::read(&p).unwrap(), &|| p.display().to_string());
            n += 1;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (k, seed) in seeds(name).iter().enumerate() {
            one(name, seed, &|| format!("seed {k}"));
            for m in 0..MUTANTS {
                let data = mutate(seed, &mut rng);
                one(name, &data, &|| format!("mutant {m} of seed {k}"));
            }
            n += 1 + MUTANTS;
        }
        counts.push(format!("{name} {n}"));
    }
    println!("inputs a target: {}", counts.join(", "));
}

/// The limit refuses what breaks it: a child process asked to allocate past it aborts, and
/// names what it ran.
#[test]
fn the_allocation_limit_aborts_and_names_the_input() {
    if std::env::var_os("SUPERREG_LIMIT_CHILD").is_some() {
        within_limit(10, &|| "the child's big vector".to_string(), || {
            std::hint::black_box(vec![1u8; 300 << 20]);
        });
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let out = std::process::Command::new(exe)
        .args([
            "--exact",
            "the_allocation_limit_aborts_and_names_the_input",
            "--nocapture",
        ])
        .env("SUPERREG_LIMIT_CHILD", "1")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("the child's big vector asks for more than 256 MiB"),
        "{err}"
    );
}

/// Writes every target's seeds into `$SUPERREG_FUZZ_SEEDS/<target>/` for `scripts/fuzz.sh`.
#[test]
#[ignore = "run by scripts/fuzz.sh"]
fn write_fuzz_seeds() {
    let dir = PathBuf::from(std::env::var("SUPERREG_FUZZ_SEEDS").expect("SUPERREG_FUZZ_SEEDS names the folder"));
    for name in TARGETS {
        let sub = dir.join(name);
        std::fs::create_dir_all(&sub).unwrap();
        for (k, seed) in seeds(name).iter().enumerate() {
            std::fs::write(sub.join(format!("seed-{k}")), seed).unwrap();
        }
        for p in shared_files(name) {
            std::fs::copy(&p, sub.join(p.file_name().unwrap())).unwrap();
        }
    }
}
