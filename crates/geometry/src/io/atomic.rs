//! Atomic file output: write a sibling temporary file, flush it, then rename over the target,
//! so a crash never leaves a half-written checkpoint or result.

use std::io::Write;
use std::path::Path;

use crate::error::Error;

pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    // Unique per process and call, so threads writing the same target never share a temp file.
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.{}.{call}.tmp", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Refuses, before any work, an output [`write_atomic`] could not write: a name that is a
/// folder, a folder that cannot be made, or one that takes no file (read-only, not a folder).
/// A file is made and removed beside the output to learn this, as the write itself would.
pub fn check_can_write(path: &Path) -> Result<(), Error> {
    let refuse = |why: &str| Error::io(path, std::io::Error::other(why.to_string()));
    if path.is_dir() {
        return Err(refuse("is a folder; name a file in it"));
    }
    let mut dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    // The nearest folder that exists: the write makes the missing ones below it.
    while !dir.exists() {
        dir = dir
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
    }
    if !dir.is_dir() {
        return Err(refuse(&format!("{} is not a folder", dir.display())));
    }
    let probe = dir.join(format!(".superreg-probe.{}.tmp", std::process::id()));
    std::fs::File::create(&probe).map_err(|e| Error::io(path, e))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn writes_and_replaces() {
        let dir = std::env::temp_dir().join(format!("superreg-atomic-{}", std::process::id()));
        let p = dir.join("sub").join("x.txt");
        super::write_atomic(&p, b"one").unwrap();
        super::write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let leftovers = std::fs::read_dir(p.parent().unwrap()).unwrap().count();
        assert_eq!(leftovers, 1);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn outputs_that_cannot_be_written_are_refused_before_the_work() {
        let dir = std::env::temp_dir().join(format!("superreg-can-write-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        super::check_can_write(&dir.join("new/sub/x.ply")).unwrap();
        assert!(!dir.join("new").exists(), "the check makes nothing");
        let e = super::check_can_write(&dir).unwrap_err().to_string();
        assert!(e.contains("is a folder"), "{e}");
        std::fs::write(dir.join("file"), b"").unwrap();
        let e = super::check_can_write(&dir.join("file/x.ply")).unwrap_err().to_string();
        assert!(e.contains("is not a folder") && e.contains("file/x.ply"), "{e}");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "no probe left behind");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
