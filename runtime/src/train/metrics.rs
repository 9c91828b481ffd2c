//! Metrics sinks: every record goes to `metrics.jsonl`; episode, eval and update records also go
//! to `episodes.csv`, `eval.csv` and `train.csv` with a fixed header. Resume truncates the files
//! back to the sizes recorded in the checkpoint, so records from the lost in-flight episode
//! vanish and the logs stay exactly those of an uninterrupted run. `compute.jsonl` is the one log
//! a resume appends to: a line per process start saying what computed the run from there on.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::Value;

pub const FILES: &[&str] = &["metrics.jsonl", "episodes.csv", "eval.csv", "train.csv"];
const COMPUTE: &str = "compute.jsonl";

pub struct Metrics {
    dir: PathBuf,
}

fn open_append(p: &Path) -> Result<File> {
    OpenOptions::new()
        .create(true)
        .append(true)
        .open(p)
        .with_context(|| format!("opening {}", p.display()))
}

impl Metrics {
    pub fn new(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir)?;
        Ok(Metrics {
            dir: dir.to_path_buf(),
        })
    }

    /// Current sizes of the files, for the checkpoint.
    pub fn sizes(&self) -> Result<Vec<u64>> {
        FILES
            .iter()
            .map(|f| {
                let p = self.dir.join(f);
                Ok(if p.exists() {
                    std::fs::metadata(p)?.len()
                } else {
                    0
                })
            })
            .collect()
    }

    /// Empties the files (a new run in a folder whose earlier run wrote no checkpoint).
    pub fn clear(&self) -> Result<()> {
        let compute = self.dir.join(COMPUTE);
        if compute.exists() {
            std::fs::remove_file(compute)?;
        }
        self.truncate(&[0; FILES.len()])
    }

    /// Truncates the files to `sizes` (resume).
    pub fn truncate(&self, sizes: &[u64]) -> Result<()> {
        for (f, &n) in FILES.iter().zip(sizes) {
            let p = self.dir.join(f);
            if p.exists() {
                let file = OpenOptions::new().write(true).open(&p)?;
                file.set_len(n)?;
            }
        }
        Ok(())
    }

    /// Writes one record of `kind` ("episode", "eval", "train") with numeric fields.
    pub fn write(&self, kind: &str, fields: &BTreeMap<String, f64>) -> Result<()> {
        let mut obj = serde_json::Map::new();
        obj.insert("kind".into(), Value::String(kind.into()));
        for (k, v) in fields {
            obj.insert(
                k.clone(),
                serde_json::Number::from_f64(*v).map_or(Value::Null, Value::Number),
            );
        }
        let mut f = open_append(&self.dir.join("metrics.jsonl"))?;
        writeln!(f, "{}", Value::Object(obj))?;
        let csv = match kind {
            "episode" => "episodes.csv",
            "eval" => "eval.csv",
            _ => "train.csv",
        };
        let p = self.dir.join(csv);
        let fresh = !p.exists() || std::fs::metadata(&p)?.len() == 0;
        let mut f = open_append(&p)?;
        if fresh {
            writeln!(
                f,
                "{}",
                fields.keys().cloned().collect::<Vec<_>>().join(",")
            )?;
        }
        let row: Vec<String> = fields.values().map(|v| format!("{v}")).collect();
        writeln!(f, "{}", row.join(","))?;
        Ok(())
    }
}

impl Metrics {
    /// Appends to `compute.jsonl` what this process computes the run with from `frame` on
    /// (at every start and resume, so a run resumed elsewhere says so).
    pub fn write_compute(&self, frame: u64, fields: &[(&str, String)]) -> Result<()> {
        let mut obj = serde_json::Map::new();
        obj.insert("frame".into(), Value::from(frame));
        for (k, v) in fields {
            obj.insert((*k).into(), Value::String(v.clone()));
        }
        let mut f = open_append(&self.dir.join(COMPUTE))?;
        writeln!(f, "{}", Value::Object(obj))?;
        Ok(())
    }
}

/// Reads `(x, y)` pairs of `key` against `x_key` from the records of `kind` in a metrics.jsonl.
pub fn read_series(path: &Path, kind: &str, x_key: &str, key: &str) -> Result<Vec<(f64, f64)>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<Value>(line) else {
            continue;
        };
        if v.get("kind").and_then(|k| k.as_str()) != Some(kind) {
            continue;
        }
        if let (Some(x), Some(y)) = (
            v.get(x_key).and_then(|x| x.as_f64()),
            v.get(key).and_then(|y| y.as_f64()),
        ) {
            out.push((x, y));
        }
    }
    Ok(out)
}
