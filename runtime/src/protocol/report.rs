//! A study's report from its results table: per task the raw final return and the normalised
//! score of each method (mean ± std over seeds), per domain and overall the mean and the IQM of
//! normalised scores with stratified-bootstrap 95% intervals (tasks the strata, as rliable does),
//! and the paper's figures as PNG: the aggregate scores of each method (Figure 1) and normalised
//! score against pre-training frames (Figure 3), plus each task's eval curves with seeds shaded.
//! Fine-tunes that plan with `mppi` also get Figure 6's comparison: the zero-shot return (the
//! evaluation at frame 0, MPPI on the snapshot's reward head before any update) beside the
//! fine-tuned one (the final evaluation), per task.
//!
//! A method is a fine-tuning condition with its explorer and snapshot
//! (`lbs@100000 snapshot-dyna_mpc`; `scratch-actor` from scratch).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

use super::matrix::Matrix;
use super::results::Row;
use super::scores::{iqm, mean_std, reference, stratified_bootstrap, Normaliser};
use crate::train::report::{
    plot_groups, plot_intervals, plot_panels, GroupSeries, Interval, Series,
};

/// Bootstrap replicates of each interval.
const REPS: usize = 2000;

/// A row's method label.
pub fn method(r: &Row) -> String {
    let c = &r.cell;
    if c.explorer.is_empty() {
        c.condition.clone()
    } else {
        format!(
            "{}@{} {}",
            super::explorer_short_name(&c.explorer),
            c.snapshot,
            c.condition
        )
    }
}

/// The reference return of a task: the paper's table, else the matrix's `[tasks_def]`.
fn task_reference(matrix: &Matrix, task: &str, by: Normaliser) -> Option<f64> {
    reference(task, by).or_else(|| {
        let d = matrix.tasks_def.get(task)?;
        match by {
            Normaliser::Dreamer => d.dreamer,
            Normaliser::Expert => d.expert,
        }
    })
}

/// A point estimate and its interval.
type Estimate = (f64, (f64, f64));

/// One aggregate: its point estimates and 95% intervals.
#[derive(Debug, Clone, PartialEq)]
pub struct Aggregate {
    pub runs: usize,
    pub mean: f64,
    pub mean_ci: (f64, f64),
    pub iqm: f64,
    pub iqm_ci: (f64, f64),
}

/// Mean and IQM over every (task, seed) score with stratified-bootstrap intervals.
pub fn aggregate(by_task: &[Vec<f64>], seed: u64) -> Aggregate {
    let all: Vec<f64> = by_task.iter().flatten().copied().collect();
    let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
    Aggregate {
        runs: all.len(),
        mean: mean(&all),
        mean_ci: stratified_bootstrap(by_task, mean, REPS, 0.95, seed),
        iqm: iqm(&all),
        iqm_ci: stratified_bootstrap(by_task, iqm, REPS, 0.95, seed),
    }
}

/// The fine-tuning rows' final returns: method → task → scores over seeds.
type Scores = BTreeMap<String, BTreeMap<String, Vec<f64>>>;

fn final_returns(rows: &[Row]) -> Scores {
    let mut out = Scores::new();
    for r in rows.iter().filter(|r| r.stage == "finetune") {
        if let Some(v) = r.final_eval() {
            out.entry(method(r))
                .or_default()
                .entry(r.cell.task.clone())
                .or_default()
                .push(v);
        }
    }
    out
}

/// What `write` produced.
pub struct Written {
    pub markdown: PathBuf,
    pub figures: Vec<PathBuf>,
}

/// Writes `report.md` and the figures into `out`.
pub fn write(matrix: &Matrix, rows: &[Row], out: &Path) -> Result<Written> {
    let returns = final_returns(rows);
    if returns.is_empty() {
        bail!("the results table has no finished fine-tuning run with an evaluation yet");
    }
    std::fs::create_dir_all(out)?;
    let mut md = String::new();
    let name = if matrix.name.is_empty() {
        "study"
    } else {
        &matrix.name
    };
    writeln!(
        md,
        "# {name}: results\n\npreset `{}`{}; final evaluation return of each fine-tuning run. \
         Normalised by the paper's Table 2 (pixel-based URLB): Dreamer@2M (the paper's \
         normaliser) and URLB's expert. Intervals: 95% stratified bootstrap over seeds within \
         tasks, {REPS} replicates.\n",
        matrix.preset,
        matrix
            .obs
            .as_ref()
            .map_or(String::new(), |o| format!(", {o} observations")),
    )?;
    writeln!(md, "## Per task (mean ± std over seeds)\n")?;
    writeln!(
        md,
        "| task | method | seeds | return | ÷ Dreamer@2M | ÷ URLB expert |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|")?;
    let mut tasks: Vec<&String> = returns.values().flat_map(|t| t.keys()).collect();
    tasks.sort();
    tasks.dedup();
    for task in &tasks {
        for (m, by_task) in &returns {
            let Some(v) = by_task.get(*task) else {
                continue;
            };
            let (mu, sd) = mean_std(v);
            let norm = |by| {
                task_reference(matrix, task, by).map_or("–".to_string(), |r| {
                    let n: Vec<f64> = v.iter().map(|x| x / r).collect();
                    let (a, b) = mean_std(&n);
                    format!("{a:.3} ± {b:.3}")
                })
            };
            writeln!(
                md,
                "| {task} | {m} | {} | {mu:.1} ± {sd:.1} | {} | {} |",
                v.len(),
                norm(Normaliser::Dreamer),
                norm(Normaliser::Expert)
            )?;
        }
    }
    let mut figures = Vec::new();
    for by in [Normaliser::Dreamer, Normaliser::Expert] {
        writeln!(md, "\n## Aggregates, normalised by {}\n", by.name())?;
        writeln!(
            md,
            "| scope | method | runs | mean [95% CI] | IQM [95% CI] |"
        )?;
        writeln!(md, "|---|---|---|---|---|")?;
        let mut overall = Vec::new();
        for (m, by_task) in &returns {
            let normalised = |keep: &dyn Fn(&str) -> bool| -> Vec<Vec<f64>> {
                by_task
                    .iter()
                    .filter(|(t, _)| keep(t))
                    .filter_map(|(t, v)| {
                        let r = task_reference(matrix, t, by)?;
                        Some(v.iter().map(|x| x / r).collect())
                    })
                    .collect()
            };
            let mut domains: Vec<String> = by_task.keys().map(|t| domain_of(matrix, t)).collect();
            domains.dedup();
            let mut scopes: Vec<(String, Vec<Vec<f64>>)> = domains
                .iter()
                .map(|d| (d.clone(), normalised(&|t: &str| &domain_of(matrix, t) == d)))
                .collect();
            if domains.len() > 1 {
                scopes.push(("overall".into(), normalised(&|_: &str| true)));
            }
            for (scope, s) in scopes.into_iter().filter(|(_, s)| !s.is_empty()) {
                let a = aggregate(&s, 7);
                writeln!(
                    md,
                    "| {scope} | {m} | {} | {:.3} [{:.3}, {:.3}] | {:.3} [{:.3}, {:.3}] |",
                    a.runs, a.mean, a.mean_ci.0, a.mean_ci.1, a.iqm, a.iqm_ci.0, a.iqm_ci.1
                )?;
                if scope == "overall" || domains.len() == 1 {
                    overall.push((m.clone(), a));
                }
            }
        }
        if overall.is_empty() {
            writeln!(md, "(no task of the table has a {} reference)", by.name())?;
            continue;
        }
        let tag = match by {
            Normaliser::Dreamer => "dreamer",
            Normaliser::Expert => "expert",
        };
        let p = out.join(format!("aggregate_{tag}.png"));
        let rows_of = |pick: fn(&Aggregate) -> Estimate| -> Vec<Interval> {
            overall
                .iter()
                .map(|(m, a)| {
                    let (value, (low, high)) = pick(a);
                    Interval {
                        label: m.clone(),
                        value,
                        low,
                        high,
                    }
                })
                .collect()
        };
        plot_intervals(
            &p,
            &format!("{name}: normalised score ({}), 95% CIs", by.name()),
            &[
                ("IQM".into(), rows_of(|a| (a.iqm, a.iqm_ci))),
                ("mean".into(), rows_of(|a| (a.mean, a.mean_ci))),
            ],
        )?;
        figures.push(p);
        // Figure 3: normalised score against the snapshot's pre-training frames, a curve per
        // explorer and condition (a single point where the study has one snapshot).
        let p = out.join(format!("snapshots_{tag}.png"));
        if let Some(()) = snapshot_figure(matrix, rows, by, &p, name)? {
            figures.push(p);
        }
    }
    if let Some(p) = zero_shot_section(rows, &mut md, out, name)? {
        figures.push(p);
    }
    for task in &tasks {
        let p = out.join(format!("curves_{task}.png"));
        curves_figure(rows, task, &p)?;
        figures.push(p);
    }
    writeln!(md, "\n## Figures\n")?;
    for f in &figures {
        let file = f.file_name().unwrap_or_default().to_string_lossy();
        writeln!(md, "![{file}]({file})")?;
    }
    let markdown = out.join("report.md");
    crate::files::atomic_write(&markdown, md.as_bytes())?;
    Ok(Written { markdown, figures })
}

/// The planner whose fine-tunes' frame-0 evaluations are zero-shot MPC (paper §4.1, Figure 6).
const ZERO_SHOT_PLANNER: &str = "mppi";

/// Zero-shot returns and fine-tuned returns over seeds.
type ZeroShotPair = (Vec<f64>, Vec<f64>);

/// (task, method) → its [`ZeroShotPair`].
type ZeroShot = BTreeMap<(String, String), ZeroShotPair>;

/// The `mppi` fine-tunes' returns: the evaluation at frame 0 (zero-shot: the snapshot's reward
/// head, no update yet) and the final evaluation after frame 0 (fine-tuned). A run of 0 frames
/// gives only the first.
fn zero_shot_returns(rows: &[Row]) -> ZeroShot {
    let mut out = ZeroShot::new();
    for r in rows
        .iter()
        .filter(|r| r.stage == "finetune" && r.cell.planner == ZERO_SHOT_PLANNER)
    {
        let e = out.entry((r.cell.task.clone(), method(r))).or_default();
        if let Some(&(0, v)) = r.evals.first() {
            e.0.push(v);
        }
        if let Some(&(f, v)) = r.evals.last() {
            if f > 0 {
                e.1.push(v);
            }
        }
    }
    out.retain(|_, (z, f)| !z.is_empty() || !f.is_empty());
    out
}

/// Figure 6's table and `zeroshot.png` (mean ± std over seeds), when the table has `mppi`
/// fine-tunes.
fn zero_shot_section(
    rows: &[Row],
    md: &mut String,
    out: &Path,
    name: &str,
) -> Result<Option<PathBuf>> {
    let zs = zero_shot_returns(rows);
    if zs.is_empty() {
        return Ok(None);
    }
    writeln!(
        md,
        "\n## Zero-shot vs fine-tuned MPC (mean ± std over seeds)\n\nThe paper's Figure 6: \
         fine-tunes planning with `{ZERO_SHOT_PLANNER}` on the snapshot's reward head (fitted to \
         the primal task's reward during pre-training, on stop-gradient features) without \
         values. Zero-shot: the evaluation at frame 0, before any update; fine-tuned: the final \
         evaluation.\n"
    )?;
    writeln!(
        md,
        "| task | method | zero-shot return | seeds | fine-tuned return | seeds |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|")?;
    let cell = |v: &[f64]| {
        if v.is_empty() {
            "–".to_string()
        } else {
            let (m, sd) = mean_std(v);
            format!("{m:.1} ± {sd:.1}")
        }
    };
    for ((task, m), (z, f)) in &zs {
        writeln!(
            md,
            "| {task} | {m} | {} | {} | {} | {} |",
            cell(z),
            z.len(),
            cell(f),
            f.len()
        )?;
    }
    // A group per task and method, two series: zero-shot and fine-tuned.
    let groups: Vec<String> = zs
        .keys()
        .map(|(t, m)| {
            let methods = zs.keys().filter(|k| &k.0 == t).count();
            if methods > 1 {
                format!("{t} {m}")
            } else {
                t.clone()
            }
        })
        .collect();
    let series = |label: &str, pick: fn(&ZeroShotPair) -> &Vec<f64>| GroupSeries {
        label: label.into(),
        values: zs
            .values()
            .map(|v| {
                let v = pick(v);
                (!v.is_empty()).then(|| {
                    let (m, sd) = mean_std(v);
                    (m, m - sd, m + sd)
                })
            })
            .collect(),
    };
    let p = out.join("zeroshot.png");
    plot_groups(
        &p,
        &format!("{name}: {ZERO_SHOT_PLANNER} zero-shot vs fine-tuned (mean ± std over seeds)"),
        "eval return",
        &groups,
        &[
            series("zero-shot (frame 0)", |v| &v.0),
            series("fine-tuned (final)", |v| &v.1),
        ],
    )?;
    Ok(Some(p))
}

/// A task's domain: URLB's, the matrix's declaration, else the task's name.
fn domain_of(matrix: &Matrix, task: &str) -> String {
    super::urlb_domain(task)
        .map(String::from)
        .or_else(|| matrix.tasks_def.get(task).and_then(|d| d.domain.clone()))
        .unwrap_or_else(|| task.to_string())
}

fn snapshot_figure(
    matrix: &Matrix,
    rows: &[Row],
    by: Normaliser,
    path: &Path,
    name: &str,
) -> Result<Option<()>> {
    // (explorer condition) → snapshot → normalised scores.
    let mut curves: BTreeMap<String, BTreeMap<u64, Vec<f64>>> = BTreeMap::new();
    for r in rows
        .iter()
        .filter(|r| r.stage == "finetune" && !r.cell.explorer.is_empty())
    {
        let (Some(v), Some(re)) = (r.final_eval(), task_reference(matrix, &r.cell.task, by)) else {
            continue;
        };
        let key = format!(
            "{} {}",
            super::explorer_short_name(&r.cell.explorer),
            r.cell.condition
        );
        curves
            .entry(key)
            .or_default()
            .entry(r.cell.snapshot)
            .or_default()
            .push(v / re);
    }
    if curves.is_empty() {
        return Ok(None);
    }
    let series: Vec<Series> = curves
        .into_iter()
        .map(|(label, at)| {
            let points = at.iter().map(|(&s, v)| (s as f64, mean_std(v).0)).collect();
            let band = at
                .iter()
                .map(|(&s, v)| {
                    let (m, sd) = mean_std(v);
                    (s as f64, m - sd, m + sd)
                })
                .collect();
            Series {
                label,
                points,
                band,
            }
        })
        .collect();
    plot_panels(
        path,
        &format!(
            "{name}: normalised score ({}) by pre-training frames, ± std",
            by.name()
        ),
        &[(format!("score ÷ {}", by.name()), series)],
    )?;
    Ok(Some(()))
}

/// A task's eval returns per method: the mean over seeds, the min–max band shaded.
fn curves_figure(rows: &[Row], task: &str, path: &Path) -> Result<()> {
    let mut by_method: BTreeMap<String, BTreeMap<u64, Vec<f64>>> = BTreeMap::new();
    let mut seeds: BTreeMap<String, usize> = BTreeMap::new();
    for r in rows
        .iter()
        .filter(|r| r.stage == "finetune" && r.cell.task == task)
    {
        *seeds.entry(method(r)).or_default() += 1;
        let at = by_method.entry(method(r)).or_default();
        for &(f, v) in &r.evals {
            at.entry(f).or_default().push(v);
        }
    }
    let series: Vec<Series> = by_method
        .into_iter()
        .map(|(m, at)| {
            let n = seeds[&m];
            Series {
                label: format!("{m} ({n} seed{})", if n == 1 { "" } else { "s" }),
                points: at.iter().map(|(&f, v)| (f as f64, mean_std(v).0)).collect(),
                band: if n > 1 {
                    at.iter()
                        .map(|(&f, v)| {
                            let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
                            let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                            (f as f64, lo, hi)
                        })
                        .collect()
                } else {
                    vec![]
                },
            }
        })
        .collect();
    plot_panels(
        path,
        &format!("{task}: eval return while fine-tuning (mean; min–max over seeds shaded)"),
        &[("eval return".into(), series)],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::matrix::Cell;

    fn row(task: &str, cond: &str, explorer: &str, seed: u64, ret: f64) -> Row {
        Row {
            id: format!("finetune/{task}-{explorer}-{cond}-s{seed}"),
            stage: "finetune".into(),
            cell: Cell {
                domain: "walker".into(),
                task: task.into(),
                explorer: explorer.into(),
                snapshot: if explorer.is_empty() { 0 } else { 50_000 },
                condition: cond.into(),
                planner: "actor".into(),
                seed,
            },
            spec: String::new(),
            config_hash: String::new(),
            frames: 1000,
            updates: 10,
            evals: vec![(0, ret / 2.0), (1000, ret)],
            wall_s: 1.0,
        }
    }

    /// The report's numbers are the definitions': mean ± std per task of return / reference,
    /// and aggregates over the (task, seed) scores.
    #[test]
    fn the_report_normalises_by_the_papers_table() {
        let rows: Vec<Row> = [(1, 454.5, 362.0), (2, 909.0, 724.0), (3, 0.0, 0.0)]
            .iter()
            .flat_map(|&(s, stand, run)| {
                [
                    row("walker_stand", "scratch-actor", "", s, stand),
                    row("walker_run", "scratch-actor", "", s, run),
                    row("walker_stand", "snapshot-actor", "lbs", s, stand),
                ]
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let m = Matrix::parse("seeds = [1, 2, 3]\ntasks = [\"walker_stand\"]").unwrap();
        let w = write(&m, &rows, dir.path()).unwrap();
        let md = std::fs::read_to_string(&w.markdown).unwrap();
        // walker_stand / 909: 0.5, 1, 0 → 0.500 ± 0.500; walker_run / 724: the same.
        assert!(
            md.contains("| walker_stand | scratch-actor | 3 | 454.5 ± 454.5 | 0.500 ± 0.500 |"),
            "{md}"
        );
        assert!(
            md.contains("| walker_run | scratch-actor | 3 | 362.0 ± 362.0 | 0.500 ± 0.500 |"),
            "{md}"
        );
        assert!(
            md.contains("| walker_stand | lbs@50000 snapshot-actor | 3 |"),
            "{md}"
        );
        // Six scores 0, 0, 0.5, 0.5, 1, 1: mean 0.5, IQM of the middle four 0.5.
        assert!(
            md.contains("| walker | scratch-actor | 6 | 0.500 ["),
            "{md}"
        );
        for f in &w.figures {
            assert!(
                std::fs::metadata(f).unwrap().len() > 1000,
                "{}",
                f.display()
            );
        }
        assert!(w
            .figures
            .iter()
            .any(|f| f.ends_with("curves_walker_run.png")));
        assert!(w
            .figures
            .iter()
            .any(|f| f.ends_with("aggregate_dreamer.png")));
        assert!(write(&m, &[], dir.path()).is_err());
        // No `mppi` fine-tune, no zero-shot section.
        assert!(!md.contains("Zero-shot"), "{md}");
        assert!(!w.figures.iter().any(|f| f.ends_with("zeroshot.png")));
    }

    /// Figure 6's numbers: per task the frame-0 evaluations of the `mppi` fine-tunes (zero-shot)
    /// and their final evaluations (fine-tuned), mean ± std over seeds; a 0-frame run counts
    /// only as zero-shot; other planners are left out.
    #[test]
    fn the_report_compares_zero_shot_and_fine_tuned_mpc() {
        let mppi = |task: &str, seed: u64, evals: Vec<(u64, f64)>| {
            let mut r = row(task, "snapshot-mppi", "p2e", seed, 0.0);
            r.cell.planner = "mppi".into();
            r.evals = evals;
            r
        };
        let mut rows: Vec<Row> = [(1, 10.0, 100.0), (2, 20.0, 200.0), (3, 30.0, 300.0)]
            .iter()
            .map(|&(s, zs, ft)| mppi("walker_stand", s, vec![(0, zs), (500, 50.0), (1000, ft)]))
            .collect();
        rows.push(mppi("walker_stand", 4, vec![(0, 40.0)]));
        rows.push(mppi("walker_run", 1, vec![(0, 5.0), (1000, 7.0)]));
        rows.push(row("walker_stand", "snapshot-actor", "p2e", 1, 900.0));
        let dir = tempfile::tempdir().unwrap();
        let m = Matrix::parse("seeds = [1, 2, 3]\ntasks = [\"walker_stand\"]").unwrap();
        let w = write(&m, &rows, dir.path()).unwrap();
        let md = std::fs::read_to_string(&w.markdown).unwrap();
        // Zero-shot 10, 20, 30, 40: 25.0 ± 12.9; fine-tuned 100, 200, 300: 200.0 ± 100.0.
        assert!(
            md.contains(
                "| walker_stand | p2e@50000 snapshot-mppi | 25.0 ± 12.9 | 4 | 200.0 ± 100.0 | 3 |"
            ),
            "{md}"
        );
        assert!(
            md.contains("| walker_run | p2e@50000 snapshot-mppi | 5.0 ± 0.0 | 1 | 7.0 ± 0.0 | 1 |"),
            "{md}"
        );
        let section = md
            .split("## Zero-shot")
            .nth(1)
            .unwrap()
            .split("\n## ")
            .next()
            .unwrap();
        assert!(!section.contains("snapshot-actor"), "{section}");
        let png = dir.path().join("zeroshot.png");
        assert!(w.figures.contains(&png), "{:?}", w.figures);
        assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    }
}
