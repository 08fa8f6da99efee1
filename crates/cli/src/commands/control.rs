//! `llmctrl control`: one decision — the model reads the prompt of a state, explains itself and
//! gives the controls; both its controls and the expert's are simulated side by side. With
//! `--closed-loop K` the model replans from the reached state every K steps, and the expert is
//! re-solved at the same replans.

use llmctrl_control::cost::{evaluate, CostWeights, Metrics};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_eval::closed_loop::{plans, ClosedLoop, Plan, Start};
use llmctrl_eval::shield::{Acting, ShieldRule};
use llmctrl_eval::{decide, Controller, ModelPolicy, Outcome};
use serde_json::json;

use crate::args::{DecodingArgs, ModelArgs, SystemArgs};
use crate::input::{input_error, parse_state};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    /// The initial state, comma-separated (e.g. `0.5,-0.3`).
    #[arg(long, allow_hyphen_values = true)]
    pub state: String,
    #[command(flatten)]
    pub model: ModelArgs,
    #[command(flatten)]
    pub decoding: DecodingArgs,
    /// Put the safety shield between the model and the plant: the plan is simulated first
    /// and replaced by the expert's when it breaks a bound or costs more than
    /// --shield-cost-ratio × the expert's J. Prints which plan acted, and why.
    #[arg(long)]
    pub shield: bool,
    /// The shield's cost threshold, a multiple of the expert's J (`inf`: bounds only).
    #[arg(long, default_value_t = 10.0)]
    pub shield_cost_ratio: f64,
    /// Replan from the reached state every K steps (1: MPC-like) on the nominal model; each
    /// replan's prompt states the remaining time and steps. The expert is re-solved at the
    /// same replans; with --shield each replan is judged before it acts.
    #[arg(long)]
    pub closed_loop: Option<usize>,
    /// Print one JSON object (prompt, answer, both outcomes).
    #[arg(long)]
    pub json: bool,
}

/// The shield rule of `--shield-cost-ratio`, checked.
pub fn shield_rule(ratio: f64) -> anyhow::Result<llmctrl_eval::shield::ShieldRule> {
    if ratio.is_nan() || ratio < 1.0 {
        return Err(input_error(format!(
            "--shield-cost-ratio {ratio}: expected a number >= 1 (or inf for bounds only)"
        )));
    }
    Ok(llmctrl_eval::shield::ShieldRule {
        max_cost_ratio: ratio.is_finite().then_some(ratio),
    })
}

fn print_outcome(who: &str, o: &Outcome) {
    let m = &o.metrics;
    let controls: Vec<String> = o
        .controls
        .iter()
        .map(|r| {
            let v: Vec<String> = r.iter().map(|a| format!("{a:.3}")).collect();
            if r.len() == 1 {
                v[0].clone()
            } else {
                format!("[{}]", v.join(", "))
            }
        })
        .collect();
    let last = o.states.last().cloned().unwrap_or_default();
    let s: Vec<String> = last.iter().map(|x| format!("{x:.4}")).collect();
    println!("{who}:");
    println!("  controls    {}", controls.join(", "));
    println!("  s_N         ({})", s.join(", "));
    println!(
        "  J = {:.5}   final error = {:.3e}   effort = {:.4}   convergence = {:.0} %   {}",
        m.cost,
        m.final_error,
        m.effort,
        100.0 * m.convergence,
        if m.constraints_satisfied {
            "all bounds hold".to_string()
        } else {
            format!(
                "{} bound violation(s), max {:.4}",
                m.violations, m.max_violation
            )
        }
    );
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let sys = args.system.system()?;
    let s0 = parse_state(sys.as_ref(), &args.state)?;
    args.decoding.check()?;
    if args.model.model == "tiny" {
        eprintln!("note: `--model tiny` has random weights: pass a trained model directory for a real decision");
    }
    let p = args.model.load(&[], args.decoding.seed)?;
    let policy = args
        .decoding
        .apply(ModelPolicy::new("model", &args.model.model, p.model, p.tok));
    let rule = shield_rule(args.shield_cost_ratio)?;
    if let Some(every) = args.closed_loop {
        return closed_loop(&args, sys.as_ref(), &s0, policy, &rule, every);
    }
    let d = decide(sys.as_ref(), &s0, &policy)?;
    let shielded = args.shield.then(|| {
        let plan: Vec<f64> = d
            .model
            .as_ref()
            .map(|o| o.controls.iter().flatten().copied().collect())
            .unwrap_or_else(|| llmctrl_tasks::decoder::zero_control(sys.as_ref()));
        let expert: Vec<f64> = d.expert.controls.iter().flatten().copied().collect();
        llmctrl_eval::shield::shield(sys.as_ref(), &s0, &d.target, &plan, &expert, &rule)
    });
    if args.json {
        let mut v = serde_json::to_value(&d)?;
        if let Some(sh) = &shielded {
            v["shield"] = serde_json::to_value(sh)?;
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let a = &d.answer;
    println!(
        "{}: s0 = {:?}, target = {:?}",
        d.system, d.initial_state, d.target
    );
    println!();
    println!("reasoning ({} characters):", a.reasoning_chars);
    println!(
        "{}",
        a.reasoning
            .as_deref()
            .unwrap_or("(no <REASONING> section)")
            .trim()
    );
    println!();
    if !a.format_ok {
        println!(
            "raw response ({} tokens):\n{}\n",
            a.tokens,
            a.response.trim_end()
        );
    }
    if let Some(e) = &a.error {
        println!("generation failed: {e}");
    }
    if a.defects.is_empty() {
        println!("decoder: the answer follows the protocol");
    } else {
        println!(
            "decoder: {}{}",
            if a.fallback {
                "no controls read, zero control used; "
            } else {
                ""
            },
            a.defects
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join("; ")
        );
    }
    match &d.model {
        Some(o) => print_outcome("model", o),
        None => println!(
            "model: simulation failed: {}",
            d.model_error.as_deref().unwrap_or("unknown")
        ),
    }
    print_outcome("expert", &d.expert);
    if let Some(r) = d.cost_ratio {
        println!("J_model / J_expert = {r:.3}");
    }
    if let Some(sh) = shielded {
        match sh.acting {
            llmctrl_eval::shield::Acting::Model => println!(
                "shield: the model's plan acts{}",
                sh.reason.map(|r| format!(" ({r})")).unwrap_or_default()
            ),
            llmctrl_eval::shield::Acting::Fallback => println!(
                "shield: the expert's plan acts instead of the model's: {}",
                sh.reason.unwrap_or_default()
            ),
        }
    }
    Ok(())
}

/// The executed controls of one loop, simulated on the nominal model.
fn loop_metrics(
    sys: &dyn System,
    s0: &[f64],
    target: &[f64],
    plan: &Plan,
) -> anyhow::Result<Metrics> {
    let traj = Simulator::default()
        .rollout(sys, s0, &plan.controls)
        .map_err(|e| anyhow::anyhow!("simulating the closed loop: {e}"))?;
    Ok(evaluate(sys, &traj, target, &CostWeights::for_system(sys)))
}

fn rounded(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x:.3}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// `--closed-loop K`: the model and the expert each replan every K steps from one start.
fn closed_loop(
    args: &Args,
    sys: &dyn System,
    s0: &[f64],
    policy: ModelPolicy,
    rule: &ShieldRule,
    every: usize,
) -> anyhow::Result<()> {
    if every == 0 || every > sys.steps() {
        return Err(input_error(format!(
            "--closed-loop {every}: expected a number of steps from 1 to {} (the horizon; {} is the open loop)",
            sys.steps(),
            sys.steps()
        )));
    }
    let target = llmctrl_tasks::strategy::expert(sys, s0)
        .map_err(|e| input_error(e.to_string()))?
        .target;
    let lp = ClosedLoop {
        every,
        sensor_noise: 0.0,
        seed: 0,
    };
    let start = [Start {
        state: s0,
        target: &target,
    }];
    let shield = args.shield.then_some(rule);
    let one = |c: &Controller, shield: Option<&ShieldRule>| -> anyhow::Result<Plan> {
        plans(sys, None, &start, c, &lp, shield, 1, false)?
            .pop()
            .ok_or_else(|| anyhow::anyhow!("the closed loop planned nothing"))
    };
    let model = one(&Controller::model(policy), shield)?;
    let expert = one(&Controller::Expert, None)?;
    let (mm, me) = (
        loop_metrics(sys, s0, &target, &model)?,
        loop_metrics(sys, s0, &target, &expert)?,
    );
    if args.json {
        let replans: Vec<_> = model
            .replans
            .iter()
            .map(|r| {
                json!({
                    "step": r.step,
                    "measured": r.measured,
                    "proposed": r.proposed,
                    "answer": r.answer,
                    "shield": r.shield,
                })
            })
            .collect();
        let v = json!({
            "system": sys.name(),
            "initial_state": s0,
            "target": target,
            "closed_loop": every,
            "model": {"controls": model.controls, "replans": replans, "metrics": mm, "shield": model.shield},
            "expert": {"controls": expert.controls, "metrics": me},
            "cost_ratio": mm.cost / me.cost.max(1e-12),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let m = sys.control_dim();
    println!(
        "{}: s0 = {s0:?}, target = {target:?}, replanning every {every} step(s)",
        sys.name()
    );
    for r in &model.replans {
        let take = every.min(sys.steps() - r.step);
        println!();
        println!("replan at step {} from ({}):", r.step, rounded(&r.measured));
        if let Some(a) = &r.answer {
            let reasoning = a.reasoning.as_deref().unwrap_or("(no <REASONING> section)");
            let first = reasoning.trim().lines().next().unwrap_or("");
            println!(
                "  reasoning   {first}{}",
                if a.format_ok { "" } else { "  [format broken]" }
            );
        }
        println!("  proposed    {}", rounded(&r.proposed[..take * m]));
        if let Some(sh) = &r.shield {
            match sh.acting {
                Acting::Model => println!("  shield      the model's plan acts"),
                Acting::Fallback => println!(
                    "  shield      the expert's plan acts instead: {}",
                    sh.reason.as_deref().unwrap_or("")
                ),
            }
        }
    }
    println!();
    let model_label = if args.shield {
        "model behind the shield"
    } else {
        "model"
    };
    for (who, plan, met) in [(model_label, &model, &mm), ("expert", &expert, &me)] {
        println!("{who} (closed loop):");
        println!("  controls    {}", rounded(&plan.controls));
        println!(
            "  J = {:.5}   final error = {:.3e}   {}",
            met.cost,
            met.final_error,
            if met.satisfies_constraints() {
                "all bounds hold".to_string()
            } else {
                format!("{} bound violation(s)", met.violations.len())
            }
        );
    }
    println!("J_model / J_expert = {:.3}", mm.cost / me.cost.max(1e-12));
    Ok(())
}
