//! Durable file writes shared by checkpoints, replay, manifests and the protocol's results table.

use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};

/// Writes `bytes` to `path` atomically: temp file in the same folder, fsync, rename, fsync dir.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().context("path has no parent")?;
    let name = path.file_name().context("path has no file name")?;
    let tmp = dir.join(format!(".{}.tmp", name.to_string_lossy()));
    {
        let mut f = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Appends `line` (one record, ending in a newline) to `path` under an exclusive lock, writing
/// `header` first when the file is new or empty, then fsyncs: processes on one machine or on the
/// nodes of a cluster sharing the folder append whole lines, never interleaved ones.
pub fn append_locked(path: &Path, header: &str, line: &str) -> Result<()> {
    let mut f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {} to append", path.display()))?;
    f.lock()
        .with_context(|| format!("locking {}", path.display()))?;
    let mut text = String::new();
    if f.metadata()?.len() == 0 {
        text.push_str(header);
    }
    text.push_str(line);
    // One write of the whole record; the lock keeps writers apart, O_APPEND keeps it at the end.
    f.write_all(text.as_bytes())
        .with_context(|| format!("appending to {}", path.display()))?;
    f.sync_all()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn appends_from_many_threads_stay_whole_lines_after_one_header() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.csv");
        std::thread::scope(|s| {
            for t in 0..4 {
                let p = &p;
                s.spawn(move || {
                    for i in 0..50 {
                        let line = format!("{t},{i},{}\n", "x".repeat(3000));
                        append_locked(p, "thread,i,pad\n", &line).unwrap();
                    }
                });
            }
        });
        let text = std::fs::read_to_string(&p).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "thread,i,pad");
        assert_eq!(lines.len(), 201);
        for l in &lines[1..] {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 3, "a torn line: {}", &l[..l.len().min(40)]);
            assert_eq!(f[2].len(), 3000);
        }
    }
}
