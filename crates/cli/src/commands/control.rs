//! `llmctrl control`: one decision — the model reads the prompt of a state, explains itself and
//! gives the controls; both its controls and the expert's are simulated side by side.

use llmctrl_eval::{decide, ModelPolicy, Outcome};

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
