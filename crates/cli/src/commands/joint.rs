//! `llmctrl run --system all --joint`: one policy and one tokenizer trained on the four
//! systems' data together (pretraining, SFT, GRPO), evaluated on each system's own eval
//! states and set against each system's own model in one table (`OUT/joint/comparison.md`).
//!
//! The joint run reads the data of the per-system runs beside it (`OUT/<system>/data`), so
//! both see the same demonstrations and the same eval states, and it trains with the
//! preset's step counts: one model for the price of one system's.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use llmctrl_eval::summary::{ControllerSummary, Summary};
use llmctrl_eval::{EvalOptions, RunDir, Stage};
use llmctrl_tasks::task_set::{interleave, shuffled_union};
use llmctrl_tasks::{JointTasks, Record, Task, Tasks};
use llmctrl_train::config::{GrpoConfig, Preset, PretrainConfig, SftConfig};
use serde::Serialize;

use super::run::Args;
use super::stages::{banner, train_stages, trained_controllers, Training};
use crate::args::read_data;
use crate::input::input_error;

/// The subdirectory of `--out` the joint model's run lives in.
pub const JOINT_DIR: &str = "joint";

/// The presets' name for the joint run: no system's special case applies to it (orbit
/// raising's small corpus, detumbling's small batch and replay).
const JOINT_PRESET: &str = "joint";

/// Everything the joint run was made with, written to `OUT/joint/config.toml`.
#[derive(Serialize)]
struct JointConfig<'a> {
    systems: Vec<&'a str>,
    preset: &'a str,
    model: &'a str,
    seed: u64,
    eval_states: usize,
    pretrain: &'a PretrainConfig,
    sft: &'a SftConfig,
    grpo: &'a GrpoConfig,
}

/// Trains, evaluates and compares the joint model of the per-system runs in `out`
/// (`out/<system>` for each of `systems`, finished).
pub fn run_joint(
    args: &Args,
    preset: Preset,
    systems: &[&'static str],
    eval_states: usize,
) -> anyhow::Result<()> {
    let out = &args.out;
    let full = args.model == "tiny";
    let tasks = JointTasks::new(
        systems
            .iter()
            .map(|s| Task::new(s))
            .collect::<Result<_, _>>()?,
    )?;
    let (mut trains, mut evals) = (Vec::new(), Vec::new());
    for s in systems {
        let (t, e) = read_data(&RunDir::new(out.join(s)).data(), s)?;
        trains.push(t);
        evals.push(e);
    }
    // The stages' own checks read the first few eval states: one of each system in turn (and
    // the corpus leaves every eval state out). The evaluation scores each system's first
    // `eval_states`, the states its own run evaluated.
    let per_system_eval: Vec<Vec<Record>> = evals
        .iter()
        .map(|e| e[..eval_states.min(e.len())].to_vec())
        .collect();
    let eval: Vec<Record> = interleave(evals);
    let train: Vec<Record> = shuffled_union(trains, args.seed);
    let (pretrain_cfg, sft_cfg, grpo_cfg) = super::run::stage_configs(args, preset, JOINT_PRESET)?;
    if grpo_cfg.closed_loop_every > 0 {
        return Err(input_error(
            "--grpo-config: closed_loop_every is for one system's GRPO; the joint run's systems have their own horizons",
        ));
    }
    let dir = out.join(JOINT_DIR);
    let run = RunDir::new(&dir);
    std::fs::create_dir_all(&dir)?;
    let config = JointConfig {
        systems: systems.to_vec(),
        preset: &args.preset,
        model: &args.model,
        seed: args.seed,
        eval_states,
        pretrain: &pretrain_cfg,
        sft: &sft_cfg,
        grpo: &grpo_cfg,
    };
    crate::guard::same_config(&run.config(), &config)?;
    llmctrl_train::checkpoint::write_atomic(&run.config(), toml::to_string(&config)?.as_bytes())?;

    train_stages(
        &Training {
            tasks: &tasks,
            model: &args.model,
            pretrained: full && pretrain_cfg.total_steps() > 0,
            train: &train,
            eval: &eval,
            pretrain: &pretrain_cfg,
            sft: &sft_cfg,
            grpo: &grpo_cfg,
            ignore_gate: args.ignore_gate || preset == Preset::Smoke,
            label: JOINT_DIR,
        },
        &run,
    )?;

    let base = (!full).then_some(args.model.as_str());
    for (task, states) in tasks.all().into_iter().zip(&per_system_eval) {
        let eval_dir = run.eval().join(task.name());
        if eval_dir.join(llmctrl_eval::output::SUMMARY_FILE).exists() {
            continue;
        }
        banner(JOINT_DIR, &format!("eval {}", task.name()), &run);
        let controllers = trained_controllers(&run, base, "joint_", sft_cfg.eval_max_new_tokens)?;
        let evaluation = llmctrl_eval::evaluate(
            task.system(),
            states,
            &controllers,
            &EvalOptions {
                limit: Some(eval_states),
                progress: true,
                shield: Some(llmctrl_eval::shield::ShieldRule::default()),
                ..EvalOptions::default()
            },
        )?;
        llmctrl_eval::write(&evaluation, &eval_dir)?;
    }
    llmctrl_eval::write_report(&dir)?;
    let table = comparison(out, systems)?;
    llmctrl_train::checkpoint::write_atomic(&dir.join("comparison.md"), table.as_bytes())?;
    print!("{table}");
    println!(
        "joint: report in {}, comparison in {}",
        run.report().join("index.html").display(),
        dir.join("comparison.md").display()
    );
    Ok(())
}

/// The wall time of the stages of the run in `dir`, in minutes (from their reports).
fn training_minutes(dir: &Path) -> Option<f64> {
    let run = RunDir::new(dir);
    let pretrain = llmctrl_train::pretrain::read_report(&run.stage(Stage::Pretrain))
        .map(|r| r.wall_s)
        .unwrap_or(0.0);
    let sft = llmctrl_train::sft::read_report(&run.stage(Stage::Sft)).ok()?;
    let grpo = llmctrl_train::grpo::read_report(&run.stage(Stage::Grpo)).ok()?;
    Some((pretrain + sft.wall_s + grpo.wall_s) / 60.0)
}

fn summary_of(dir: PathBuf) -> anyhow::Result<Summary> {
    let path = dir.join(llmctrl_eval::output::SUMMARY_FILE);
    llmctrl_eval::output::read_summary(&path)
        .map_err(|e| input_error(format!("{}: {e}", path.display())))
}

/// One table row: final error mean (median), J/J* median, format, shielded final error.
fn row(
    table: &mut String,
    system: &str,
    model: &str,
    c: &ControllerSummary,
    shielded: Option<&ControllerSummary>,
    minutes: Option<f64>,
) {
    let fe = c.final_error.as_ref();
    let num = |v: Option<f64>, p: usize| v.map_or("–".to_string(), |v| format!("{v:.p$}"));
    let _ = writeln!(
        table,
        "| {system} | {model} | {} ({}) | {} | {} | {} | {} |",
        num(fe.map(|s| s.mean), 4),
        num(fe.map(|s| s.median), 4),
        num(c.cost_ratio.as_ref().map(|s| s.median), 2),
        num(c.format_compliance.map(|f| 100.0 * f), 0),
        num(
            shielded
                .and_then(|s| s.final_error.as_ref())
                .map(|s| s.mean),
            4
        ),
        num(minutes, 1),
    );
}

/// The joint model against each system's own, on the same eval states. Refuses when the two
/// evaluations did not score the same states (their experts' results differ).
fn comparison(out: &Path, systems: &[&str]) -> anyhow::Result<String> {
    let joint_dir = out.join(JOINT_DIR);
    let joint_minutes = training_minutes(&joint_dir);
    let mut t = String::from(
        "| system | model | final error mean (median) | J/J* median | format % | behind the shield | training min |\n|---|---|---|---|---|---|---|\n",
    );
    for s in systems {
        let own = summary_of(RunDir::new(out.join(s)).eval())?;
        let joint = summary_of(RunDir::new(&joint_dir).eval().join(s))?;
        let expert = |x: &Summary| {
            x.controller("expert")
                .and_then(|c| c.final_error.as_ref())
                .map(|f| (f.n, f.mean))
        };
        if own.states != joint.states || expert(&own) != expert(&joint) {
            return Err(input_error(format!(
                "{s}: the joint evaluation and {}'s own did not score the same eval states",
                out.join(s).display()
            )));
        }
        if let Some(z) = own.controller("zero") {
            row(&mut t, s, "zero control", z, None, None);
        }
        let own_minutes = training_minutes(&out.join(s));
        for (summary, prefix, minutes) in
            [(&own, "", own_minutes), (&joint, "joint_", joint_minutes)]
        {
            for stage in ["sft", "grpo"] {
                let name = format!("{prefix}{stage}");
                if let Some(c) = summary.controller(&name) {
                    let label = if prefix.is_empty() {
                        format!("own {stage}")
                    } else {
                        format!("joint {stage}")
                    };
                    let shielded = summary.controller(&format!("{name}+shield"));
                    row(&mut t, s, &label, c, shielded, minutes);
                }
            }
        }
    }
    let _ = writeln!(
        t,
        "\nTraining minutes: each system's own model (pretraining, SFT and GRPO), and the one joint model for all {} systems.",
        systems.len()
    );
    Ok(t)
}
