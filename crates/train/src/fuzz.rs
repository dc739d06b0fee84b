//! Fuzzing entry points of the train crate's parsers, as `superreg_geometry::fuzz` has them for
//! the readers: the checkpoint container with its JSON header and stored config, and a TOML
//! config. A crash is a panic; an error is the right answer to a bad file.

use std::path::Path;

use crate::checkpoint;
use crate::config::Config;

/// The targets by name: the folder of their corpus under `fuzz/corpus`.
pub const TARGETS: [&str; 2] = ["checkpoint", "config"];

/// Runs the target `name` on `data`; panics on an unknown name.
pub fn run(name: &str, data: &[u8]) {
    match name {
        "checkpoint" => {
            if let Ok(parts) = checkpoint::parse_parts(data, Path::new("fuzz.ckpt")) {
                // What a checkpoint's config promises, its run folder's `config.toml` must read back.
                let text = parts.config.to_toml();
                Config::parse(&text).expect("a parsed config's own TOML reads back");
            }
        }
        "config" => {
            if let Ok(cfg) = std::str::from_utf8(data)
                .map_err(|e| e.to_string())
                .and_then(|t| Config::parse(t).map_err(|e| e.to_string()))
            {
                Config::parse(&cfg.to_toml()).expect("a parsed config's own TOML reads back");
            }
        }
        other => panic!("no fuzz target `{other}`; the targets are {TARGETS:?}"),
    }
}

/// Seeds of the targets: a checkpoint of the demo config with its records cut to a few bytes
/// (the container and header are what the target reads), and every config the project ships.
pub fn seeds(name: &str) -> Vec<Vec<u8>> {
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut files: Vec<_> = std::fs::read_dir(&configs)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    files.sort();
    let texts: Vec<Vec<u8>> = files.iter().filter_map(|p| std::fs::read(p).ok()).collect();
    match name {
        "config" => texts,
        "checkpoint" => {
            let cfg =
                Config::parse(std::str::from_utf8(&texts[0]).expect("configs are text")).expect("a shipped config");
            vec![checkpoint::container(&cfg, b"model record", b"")]
        }
        other => panic!("no fuzz target `{other}`; the targets are {TARGETS:?}"),
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use superreg_geometry::fuzz::mutate;

    use super::*;

    /// Each target on its seeds and on seeded mutants of them, as the readers' replay test
    /// runs theirs: a panic fails it. The seeds themselves parse.
    #[test]
    fn parsers_survive_seeds_and_mutants() {
        for name in TARGETS {
            let mut rng = ChaCha8Rng::seed_from_u64(11);
            let seeds = seeds(name);
            assert!(!seeds.is_empty(), "{name}");
            for (k, seed) in seeds.iter().enumerate() {
                match name {
                    "checkpoint" => assert!(checkpoint::parse_parts(seed, Path::new("s")).is_ok(), "seed {k}"),
                    _ => assert!(Config::parse(std::str::from_utf8(seed).unwrap()).is_ok(), "seed {k}"),
                }
                for m in 0..1500 {
                    let data = mutate(seed, &mut rng);
                    let ok = std::panic::catch_unwind(|| run(name, &data)).is_ok();
                    assert!(
                        ok,
                        "`{name}` panicked on mutant {m} of seed {k}: {:?}",
                        String::from_utf8_lossy(&data)
                    );
                }
            }
        }
    }

    /// Writes every target's seeds into `$SUPERREG_FUZZ_SEEDS/<target>/` for `scripts/fuzz.sh`.
    #[test]
    #[ignore = "run by scripts/fuzz.sh --all"]
    fn write_fuzz_seeds() {
        let dir = std::path::PathBuf::from(
            std::env::var("SUPERREG_FUZZ_SEEDS").expect("SUPERREG_FUZZ_SEEDS names the folder"),
        );
        for name in TARGETS {
            let sub = dir.join(name);
            std::fs::create_dir_all(&sub).unwrap();
            for (k, seed) in seeds(name).iter().enumerate() {
                std::fs::write(sub.join(format!("seed-{k}")), seed).unwrap();
            }
        }
    }
}
