//! The results table: one CSV row per finished run, appended under a lock
//! ([`crate::files::append_locked`]), so local workers and Slurm tasks on several nodes may
//! share it. A run's last row wins when a table holds two (a row appended again after a crash).

use std::path::Path;

use anyhow::{bail, Context, Result};

use super::matrix::{fnv1a, Cell, Run};
use crate::checkpoint::RunCheckpoints;
use crate::train::metrics::read_series;
use crate::train::Trainer;

/// The table's columns, in order.
pub const COLUMNS: [&str; 16] = [
    "id",
    "stage",
    "domain",
    "task",
    "explorer",
    "snapshot",
    "condition",
    "planner",
    "seed",
    "spec",
    "config_hash",
    "frames",
    "updates",
    "final_eval",
    "eval_returns",
    "wall_s",
];

/// One finished run.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub id: String,
    pub stage: String,
    pub cell: Cell,
    /// [`Run::spec_hash`] of the run that made it.
    pub spec: String,
    /// FNV-1a of the run's stored config in TOML, its snapshot path left out.
    pub config_hash: String,
    pub frames: u64,
    pub updates: u64,
    /// (frame, return) of every evaluation, in order (none for a pre-training).
    pub evals: Vec<(u64, f64)>,
    /// Training wall time summed over the run's processes (resumes included).
    pub wall_s: f64,
}

impl Row {
    /// The last evaluation's return.
    pub fn final_eval(&self) -> Option<f64> {
        self.evals.last().map(|e| e.1)
    }

    /// Reads a finished run's folder into its row.
    pub fn from_run_dir(run: &Run, dir: &Path) -> Result<Row> {
        let ckpt = RunCheckpoints::new(dir);
        // The config as a resume reads it (a key added since takes the value the run had).
        let mut cfg = Trainer::checkpoint_config(dir)
            .with_context(|| format!("reading the last checkpoint of {}", dir.display()))?;
        if let Some(f) = &mut cfg.finetune {
            f.from.clear();
        }
        let state: serde_json::Value = {
            let st = ckpt.latest()?.join(crate::checkpoint::STATE_FILE);
            let md = crate::checkpoint::read_metadata(&st)?;
            serde_json::from_str(md.get("state").context("no training state")?)?
        };
        let metrics = dir.join("metrics.jsonl");
        let evals = read_series(&metrics, "eval", "frame", "return")?
            .into_iter()
            .map(|(f, r)| (f as u64, r))
            .collect();
        // The world model's optimiser steps: one per update of the loop, whatever the explorer trains.
        let updates = state["model_opt_t"].as_u64().unwrap_or(0);
        Ok(Row {
            id: run.id.clone(),
            stage: run.stage.name().into(),
            cell: run.cell.clone(),
            spec: run.spec_hash(),
            config_hash: format!("{:016x}", fnv1a(toml::to_string(&cfg)?.as_bytes())),
            frames: checkpoint_frames(dir)?.unwrap_or(0),
            updates,
            evals,
            wall_s: state["elapsed_secs"].as_f64().unwrap_or(0.0),
        })
    }

    fn to_csv(&self) -> String {
        let c = &self.cell;
        let evals: Vec<String> = self
            .evals
            .iter()
            .map(|(f, r)| format!("{f}:{r:.3}"))
            .collect();
        let fields = [
            self.id.clone(),
            self.stage.clone(),
            c.domain.clone(),
            c.task.clone(),
            c.explorer.clone(),
            c.snapshot.to_string(),
            c.condition.clone(),
            c.planner.clone(),
            c.seed.to_string(),
            self.spec.clone(),
            self.config_hash.clone(),
            self.frames.to_string(),
            self.updates.to_string(),
            self.final_eval()
                .map_or(String::new(), |v| format!("{v:.3}")),
            evals.join(";"),
            format!("{:.1}", self.wall_s),
        ];
        let quoted: Vec<String> = fields.iter().map(|f| quote(f)).collect();
        quoted.join(",") + "\n"
    }

    fn from_fields(f: &[String]) -> Result<Row> {
        if f.len() != COLUMNS.len() {
            bail!("{} fields, expected {}", f.len(), COLUMNS.len());
        }
        let num = |i: usize| -> Result<u64> {
            f[i].parse().with_context(|| {
                format!("column {} = `{}` is not a whole number", COLUMNS[i], f[i])
            })
        };
        let mut evals = Vec::new();
        for e in f[14].split(';').filter(|e| !e.is_empty()) {
            let (frame, ret) = e
                .split_once(':')
                .with_context(|| format!("eval_returns entry `{e}`: expected frame:return"))?;
            evals.push((frame.parse()?, ret.parse()?));
        }
        Ok(Row {
            id: f[0].clone(),
            stage: f[1].clone(),
            cell: Cell {
                domain: f[2].clone(),
                task: f[3].clone(),
                explorer: f[4].clone(),
                snapshot: num(5)?,
                condition: f[6].clone(),
                planner: f[7].clone(),
                seed: num(8)?,
            },
            spec: f[9].clone(),
            config_hash: f[10].clone(),
            frames: num(11)?,
            updates: num(12)?,
            evals,
            wall_s: f[15]
                .parse()
                .with_context(|| format!("wall_s = `{}`", f[15]))?,
        })
    }
}

/// The frames of a run folder's newest checkpoint (`ckpt/LATEST`), if it has one.
pub fn checkpoint_frames(dir: &Path) -> Result<Option<u64>> {
    let ckpt = RunCheckpoints::new(dir);
    if !ckpt.exists() {
        return Ok(None);
    }
    let latest = ckpt.latest()?;
    let name = latest.file_name().map(|n| n.to_string_lossy().to_string());
    let frames = name
        .as_deref()
        .and_then(|n| n.parse().ok())
        .with_context(|| {
            format!(
                "{}: a checkpoint folder not named by frames",
                latest.display()
            )
        })?;
    Ok(Some(frames))
}

/// RFC 4180 quoting, only where needed.
fn quote(f: &str) -> String {
    if f.contains([',', '"', '\n']) {
        format!("\"{}\"", f.replace('"', "\"\""))
    } else {
        f.to_string()
    }
}

/// Splits one CSV line (RFC 4180; no newlines inside fields).
fn split_csv(line: &str) -> Vec<String> {
    let mut out = vec![String::new()];
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(ch) = chars.next() {
        match (ch, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                chars.next();
                out.last_mut().unwrap().push('"');
            }
            ('"', _) => quoted = !quoted,
            (',', false) => out.push(String::new()),
            _ => out.last_mut().unwrap().push(ch),
        }
    }
    out
}

/// The results table of a study root.
pub struct Table {
    pub path: std::path::PathBuf,
}

impl Table {
    pub fn new(path: &Path) -> Self {
        Table {
            path: path.to_path_buf(),
        }
    }

    /// Appends a row (the header first on a new file).
    pub fn append(&self, row: &Row) -> Result<()> {
        crate::files::append_locked(&self.path, &(COLUMNS.join(",") + "\n"), &row.to_csv())
    }

    /// Every run's last row, in the order first seen; a missing table is empty. A line that does
    /// not parse is an error naming the file and line.
    pub fn rows(&self) -> Result<Vec<Row>> {
        let text = match std::fs::read_to_string(&self.path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
            Err(e) => return Err(e).with_context(|| format!("reading {}", self.path.display())),
        };
        let mut rows: Vec<Row> = Vec::new();
        for (i, line) in text.lines().enumerate() {
            if i == 0 {
                if line != COLUMNS.join(",") {
                    bail!(
                        "{}: the header is not the results table's ({}); is this a results.csv?",
                        self.path.display(),
                        COLUMNS.join(",")
                    );
                }
                continue;
            }
            if line.is_empty() {
                continue;
            }
            let row = Row::from_fields(&split_csv(line))
                .with_context(|| format!("{} line {}", self.path.display(), i + 1))?;
            match rows.iter_mut().find(|r| r.id == row.id) {
                Some(r) => *r = row,
                None => rows.push(row),
            }
        }
        Ok(rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(id: &str, seed: u64, evals: Vec<(u64, f64)>) -> Row {
        Row {
            id: id.into(),
            stage: "finetune".into(),
            cell: Cell {
                domain: "walker".into(),
                task: "walker_run".into(),
                explorer: "./my, \"odd\" explorer.so".into(),
                snapshot: 100_000,
                condition: "snapshot-actor".into(),
                planner: "actor".into(),
                seed,
            },
            spec: "00ff".into(),
            config_hash: "abcd".into(),
            frames: 100_000,
            updates: 9600,
            evals,
            wall_s: 12.5,
        }
    }

    #[test]
    fn rows_round_trip_and_the_last_row_of_a_run_wins() {
        let dir = tempfile::tempdir().unwrap();
        let t = Table::new(&dir.path().join("results.csv"));
        assert!(t.rows().unwrap().is_empty());
        let a = row("a", 1, vec![(0, 10.0), (5000, 20.5)]);
        let b = row("b", 2, vec![]);
        t.append(&a).unwrap();
        t.append(&b).unwrap();
        let a2 = row("a", 1, vec![(0, 10.0), (5000, 21.0)]);
        t.append(&a2).unwrap();
        assert_eq!(t.rows().unwrap(), vec![a2.clone(), b]);
        assert_eq!(a2.final_eval(), Some(21.0));
        // A torn or foreign file is refused with its name and line.
        std::fs::write(&t.path, format!("{}\na,b\n", COLUMNS.join(","))).unwrap();
        let e = format!("{:#}", t.rows().unwrap_err());
        assert!(
            e.contains("results.csv line 2") && e.contains("2 fields"),
            "{e}"
        );
        std::fs::write(&t.path, "x,y\n").unwrap();
        assert!(format!("{:#}", t.rows().unwrap_err()).contains("is this a results.csv"));
    }
}
