//! `reverie plot`: a run's learning curves, several runs' metric side by side, or evaluation
//! returns grouped over seeds.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use crate::train::metrics::read_series;
use crate::train::report::{plot_panels, smooth, Series};

#[derive(Args, Debug)]
pub(super) struct PlotArgs {
    /// Run folder with metrics.jsonl; several: one panel per run of --key (e.g. the intrinsic
    /// reward of each explorer's pre-training).
    #[arg(required = true, num_args = 1..)]
    runs: Vec<PathBuf>,
    /// Output PNG (default <run>/curves.png; required for several runs).
    #[arg(short, long)]
    out: Option<PathBuf>,
    /// The update metric compared across several runs.
    #[arg(long, default_value = "imag_reward_raw")]
    key: String,
    /// Compare the runs' evaluation returns in one panel instead: runs named alike but for a
    /// `-s<seed>` suffix are one curve, their mean with the min–max band over seeds shaded.
    #[arg(long)]
    eval: bool,
}

pub(super) fn run(a: &PlotArgs) -> Result<()> {
    if a.eval {
        return plot_eval(a);
    }
    if a.runs.len() > 1 {
        return plot_compare(a);
    }
    let run = &a.runs[0];
    let m = run.join("metrics.jsonl");
    let ep = read_series(&m, "episode", "frame", "return")?;
    let ev = read_series(&m, "eval", "frame", "return")?;
    // A pre-training run reads no env reward: its first panel is the explorer's reward.
    let mut panels = if ep.is_empty() && ev.is_empty() {
        vec![(
            "intrinsic reward (imagined)".to_string(),
            vec![
                Series::line("raw", read_series(&m, "train", "frame", "imag_reward_raw")?),
                Series::line(
                    "normalised",
                    read_series(&m, "train", "frame", "imag_reward")?,
                ),
            ],
        )]
    } else {
        vec![(
            "return".to_string(),
            vec![
                Series::line("eval (noise-free actor or planner)", ev),
                Series::line("train episodes (moving avg 10)", smooth(&ep, 10)),
            ],
        )]
    };
    let train = |keys: &[&str]| -> Result<Vec<Series>> {
        keys.iter()
            .map(|k| {
                Ok(Series::line(
                    k.to_string(),
                    read_series(&m, "train", "frame", k)?,
                ))
            })
            .collect()
    };
    // The observation loss has its own panel: from pixels it is ~10^4 (it includes the Gaussian's
    // constant, 0.92 per pixel value) and would flatten the reward and KL curves.
    panels.push(("observation loss".into(), train(&["obs_loss"])?));
    panels.push((
        "reward and KL losses".into(),
        train(&["reward_loss", "kl_loss"])?,
    ));
    panels.push((
        "actor-critic".into(),
        train(&["imag_return", "critic_loss"])?,
    ));
    // An explorer's own metrics (names the learner does not write) get a panel of their own.
    let own: Vec<String> = explorer_metric_names(&m)?;
    if !own.is_empty() {
        let keys: Vec<&str> = own.iter().map(String::as_str).collect();
        panels.push(("explorer".into(), train(&keys)?));
    }
    let out = a.out.clone().unwrap_or_else(|| run.join("curves.png"));
    let title = run
        .file_name()
        .map_or("run".into(), |s| s.to_string_lossy().to_string());
    plot_panels(&out, &title, &panels)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// The name of a run without its seed: `lbs-actor-s3` → `lbs-actor`.
fn without_seed(name: &str) -> &str {
    match name.rsplit_once("-s") {
        Some((stem, seed)) if !seed.is_empty() && seed.bytes().all(|b| b.is_ascii_digit()) => stem,
        _ => name,
    }
}

/// A run's (frame, value) points.
type Curve = Vec<(f64, f64)>;

/// Mean and (x, min, max) over seeds at each frame where any seed evaluated.
fn over_seeds(seeds: &[Curve]) -> (Curve, Vec<(f64, f64, f64)>) {
    let mut at: std::collections::BTreeMap<u64, Vec<f64>> = Default::default();
    for s in seeds {
        for &(x, y) in s {
            at.entry(x as u64).or_default().push(y);
        }
    }
    let mean = at
        .iter()
        .map(|(&x, ys)| (x as f64, ys.iter().sum::<f64>() / ys.len() as f64))
        .collect();
    let band = at
        .iter()
        .map(|(&x, ys)| {
            let lo = ys.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            (x as f64, lo, hi)
        })
        .collect();
    (mean, band)
}

/// One panel: each group of runs (named alike but for the seed) as its mean eval return, with
/// the spread over seeds shaded; the table of means printed.
fn plot_eval(a: &PlotArgs) -> Result<()> {
    let out = a.out.clone().context("--eval needs --out for the PNG")?;
    let mut groups: Vec<(String, Vec<Curve>)> = Vec::new();
    for run in &a.runs {
        let name = run
            .file_name()
            .map_or("run".into(), |s| s.to_string_lossy().to_string());
        let points = read_series(&run.join("metrics.jsonl"), "eval", "frame", "return")?;
        if points.is_empty() {
            bail!(
                "{} has no evaluation records (eval every 0 frames?)",
                run.display()
            );
        }
        let stem = without_seed(&name).to_string();
        match groups.iter_mut().find(|(g, _)| *g == stem) {
            Some((_, seeds)) => seeds.push(points),
            None => groups.push((stem, vec![points])),
        }
    }
    let mut series = Vec::new();
    for (name, seeds) in &groups {
        let (mean, band) = over_seeds(seeds);
        let row: Vec<String> = mean.iter().map(|(x, y)| format!("{x}: {y:.1}")).collect();
        println!("{name} ({} seed(s)): {}", seeds.len(), row.join(", "));
        let label = format!(
            "{name} ({} seed{})",
            seeds.len(),
            if seeds.len() == 1 { "" } else { "s" }
        );
        series.push(Series {
            label,
            points: mean,
            band: if seeds.len() > 1 { band } else { Vec::new() },
        });
    }
    plot_panels(&out, "evaluation return", &[("eval return".into(), series)])?;
    println!("wrote {}", out.display());
    Ok(())
}

/// One panel per run: `--key` of its update records against frames.
fn plot_compare(a: &PlotArgs) -> Result<()> {
    let out = a
        .out
        .clone()
        .context("several runs need --out for the comparison PNG")?;
    let mut panels = Vec::new();
    for run in &a.runs {
        let name = run
            .file_name()
            .map_or("run".into(), |s| s.to_string_lossy().to_string());
        let points = read_series(&run.join("metrics.jsonl"), "train", "frame", &a.key)?;
        if points.is_empty() {
            bail!("{} has no `{}` in its update records", run.display(), a.key);
        }
        panels.push((
            name.clone(),
            vec![Series::line(format!("{name}: {}", a.key), points)],
        ));
    }
    plot_panels(&out, &a.key, &panels)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// The keys of a run's update records that the learner does not write: the explorer's metrics.
fn explorer_metric_names(metrics: &std::path::Path) -> Result<Vec<String>> {
    let learner = serde_json::to_value(crate::train::dreamer::UpdateMetrics::default())?;
    let text = std::fs::read_to_string(metrics)
        .with_context(|| format!("reading {}", metrics.display()))?;
    let first = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v.get("kind").and_then(|k| k.as_str()) == Some("train"));
    let Some(serde_json::Value::Object(rec)) = first else {
        return Ok(vec![]);
    };
    Ok(rec
        .keys()
        .filter(|k| !["kind", "frame", "update"].contains(&k.as_str()) && learner.get(k).is_none())
        .cloned()
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eval_curves_group_runs_by_name_without_the_seed() {
        assert_eq!(without_seed("lbs-actor-s12"), "lbs-actor");
        assert_eq!(without_seed("scratch-dyna_mpc-s1"), "scratch-dyna_mpc");
        assert_eq!(without_seed("runs-s"), "runs-s");
        assert_eq!(without_seed("walker-stand"), "walker-stand");
        assert_eq!(without_seed("a-s1x"), "a-s1x");
        // A frame the second seed has not reached yet counts the first alone.
        let (mean, band) = over_seeds(&[
            vec![(0.0, 10.0), (5000.0, 30.0), (10000.0, 50.0)],
            vec![(0.0, 20.0), (5000.0, 10.0)],
        ]);
        assert_eq!(mean, vec![(0.0, 15.0), (5000.0, 20.0), (10000.0, 50.0)]);
        assert_eq!(
            band,
            vec![
                (0.0, 10.0, 20.0),
                (5000.0, 10.0, 30.0),
                (10000.0, 50.0, 50.0)
            ]
        );
    }
}
