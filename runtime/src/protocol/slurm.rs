//! A plan as Slurm job arrays: one array per stage, one run per array task
//! (`reverie protocol exec <root> --stage S --index $SLURM_ARRAY_TASK_ID`), the fine-tuning
//! array submitted with `--dependency=afterok:<pre-training array>` and every task with
//! `--requeue` (a requeued task resumes its run from its last checkpoint: [`super::runner::exec`]).

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};

use super::matrix::{Plan, Stage};
use super::runner::Root;
use crate::files::atomic_write;

/// What the scripts ask of Slurm.
#[derive(Debug, Clone)]
pub struct SlurmOptions {
    /// The `reverie` binary the tasks run (an absolute path every node can read).
    pub exe: PathBuf,
    /// CPUs per task (the run's threads).
    pub cpus: usize,
    /// Memory per task, in MiB (0: Slurm's default).
    pub mem_mb: u64,
    /// `--partition` (empty: the default partition).
    pub partition: String,
    /// `--time` per task (empty: the partition's limit).
    pub time: String,
    /// Extra `#SBATCH` lines, e.g. `--gres=gpu:1` (without the `#SBATCH ` prefix).
    pub extra: Vec<String>,
    /// Global `reverie` arguments (`--plugin-path ...`).
    pub global_args: Vec<String>,
    /// Where the runs train (`--device`; cuda with `--sbatch=--gres=gpu:1`).
    pub device: String,
}

/// Single-quotes a word for sh.
fn sh(word: &str) -> String {
    format!("'{}'", word.replace('\'', r"'\''"))
}

/// The batch script of one stage's array, or `None` when the stage has no runs.
pub fn script(root: &Root, plan: &Plan, stage: Stage, o: &SlurmOptions) -> Option<String> {
    let n = plan.stage(stage).count();
    if n == 0 {
        return None;
    }
    let name = if plan.matrix.name.is_empty() {
        "reverie".to_string()
    } else {
        plan.matrix.name.clone()
    };
    let logs = root.dir.join("logs");
    let mut s = String::from("#!/bin/bash\n");
    let mut line = |l: String| {
        s.push_str("#SBATCH ");
        s.push_str(&l);
        s.push('\n');
    };
    line(format!("--job-name={name}-{}", stage.name()));
    line(format!("--array=0-{}", n - 1));
    line(format!("--cpus-per-task={}", o.cpus));
    line("--ntasks=1".into());
    line("--requeue".into());
    line(format!(
        "--output={}",
        logs.join(format!("slurm-{}-%A_%a.out", stage.name()))
            .display()
    ));
    if o.mem_mb > 0 {
        line(format!("--mem={}M", o.mem_mb));
    }
    if !o.partition.is_empty() {
        line(format!("--partition={}", o.partition));
    }
    if !o.time.is_empty() {
        line(format!("--time={}", o.time));
    }
    for e in &o.extra {
        line(e.clone());
    }
    s.push_str(&format!(
        "# {n} {} runs of {}; task i runs the i-th (`reverie protocol status` lists them)\n",
        stage.name(),
        root.plan_path().display()
    ));
    s.push_str("set -euo pipefail\n");
    let global: Vec<String> = o.global_args.iter().map(|a| sh(a)).collect();
    s.push_str(&format!(
        "exec {} {} protocol exec {} --stage {} --index \"$SLURM_ARRAY_TASK_ID\" --threads \"${{SLURM_CPUS_PER_TASK:-{}}}\" --device {}\n",
        sh(&o.exe.display().to_string()),
        global.join(" "),
        sh(&root.dir.display().to_string()),
        stage.name(),
        o.cpus,
        sh(&o.device)
    ));
    Some(s)
}

/// The scripts written, and the submit script chaining them.
pub struct Written {
    pub pretrain: Option<PathBuf>,
    pub finetune: Option<PathBuf>,
    pub submit: PathBuf,
}

/// Writes `<root>/slurm/{pretrain,finetune}.sbatch` and `submit.sh` (sbatch the pre-training
/// array, then the fine-tuning array after it).
pub fn write(root: &Root, plan: &Plan, o: &SlurmOptions) -> Result<Written> {
    let dir = root.dir.join("slurm");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut paths = [None, None];
    for (i, stage) in [Stage::Pretrain, Stage::Finetune].into_iter().enumerate() {
        if let Some(text) = script(root, plan, stage, o) {
            let p = dir.join(format!("{}.sbatch", stage.name()));
            atomic_write(&p, text.as_bytes())?;
            paths[i] = Some(p);
        }
    }
    let [pretrain, finetune] = paths;
    let mut submit = String::from(
        "#!/bin/bash\n# Submits the study's arrays; prints their job ids (pre-training first).\nset -euo pipefail\n",
    );
    match (&pretrain, &finetune) {
        (Some(p), Some(f)) => submit.push_str(&format!(
            "pre=$(sbatch --parsable {})\necho \"$pre\"\nsbatch --parsable --dependency=afterok:\"${{pre%%;*}}\" {}\n",
            sh(&p.display().to_string()),
            sh(&f.display().to_string())
        )),
        (Some(p), None) | (None, Some(p)) => {
            submit.push_str(&format!("sbatch --parsable {}\n", sh(&p.display().to_string())))
        }
        (None, None) => bail!("the plan has no runs"),
    }
    let submit_path = dir.join("submit.sh");
    atomic_write(&submit_path, submit.as_bytes())?;
    Ok(Written {
        pretrain,
        finetune,
        submit: submit_path,
    })
}

/// Runs `submit.sh`: the job ids, pre-training array first.
pub fn submit(written: &Written) -> Result<Vec<String>> {
    let out = Command::new("bash")
        .arg(&written.submit)
        .output()
        .context("running bash for submit.sh")?;
    if !out.status.success() {
        bail!(
            "{} failed: {}(is Slurm's `sbatch` on PATH, and munged and slurmctld running?)",
            written.submit.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| l.split(';').next().unwrap_or(l).trim().to_string())
        .filter(|l| !l.is_empty())
        .collect())
}

/// The run of array task `index` of a stage.
pub fn task_run<'a>(plan: &'a Plan, stage: Stage, index: usize, root: &Path) -> Result<&'a str> {
    let runs: Vec<_> = plan.stage(stage).collect();
    match runs.get(index) {
        Some(r) => Ok(&r.id),
        None => bail!(
            "{} has {} {} runs; array index {index} is past them (a script of another plan?)",
            root.join("plan.json").display(),
            runs.len(),
            stage.name()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::matrix::Matrix;

    #[test]
    fn each_stage_is_one_requeueable_array_and_fine_tuning_waits_for_pre_training() {
        let plan = Matrix::parse(
            "name = \"t\"\npreset = \"tiny\"\ntasks = [\"walker_run\", \"walker_stand\"]\n\
             explorers = [\"lbs\", \"icm\"]\nsnapshots = [600]\nseeds = [1, 2]\n",
        )
        .unwrap()
        .expand()
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let root = Root::new(dir.path());
        let o = SlurmOptions {
            exe: "/opt/reverie bin/reverie".into(),
            cpus: 1,
            mem_mb: 2000,
            partition: String::new(),
            time: "01:00:00".into(),
            extra: vec![],
            global_args: vec![],
            device: "cuda:0".into(),
        };
        let w = write(&root, &plan, &o).unwrap();
        let pre = std::fs::read_to_string(w.pretrain.unwrap()).unwrap();
        assert!(pre.contains("#SBATCH --array=0-3\n"), "{pre}");
        assert!(pre.contains("#SBATCH --requeue\n") && pre.contains("#SBATCH --mem=2000M\n"));
        assert!(
            pre.contains("'/opt/reverie bin/reverie'  protocol exec"),
            "{pre}"
        );
        assert!(pre.contains("--stage pretrain --index \"$SLURM_ARRAY_TASK_ID\""));
        assert!(pre.trim_end().ends_with("--device 'cuda:0'"), "{pre}");
        let ft = std::fs::read_to_string(w.finetune.unwrap()).unwrap();
        assert!(ft.contains("#SBATCH --array=0-7\n"), "{ft}");
        let submit = std::fs::read_to_string(&w.submit).unwrap();
        assert!(submit.contains("--dependency=afterok:"), "{submit}");
        assert_eq!(
            task_run(&plan, Stage::Finetune, 7, dir.path()).unwrap(),
            plan.stage(Stage::Finetune).last().unwrap().id
        );
        assert!(format!(
            "{:#}",
            task_run(&plan, Stage::Pretrain, 4, dir.path()).unwrap_err()
        )
        .contains("has 4 pretrain runs"));
    }
}
