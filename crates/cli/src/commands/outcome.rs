//! The shared printout of a simulated control sequence (table or one JSON object).

use llmctrl_control::cost::Metrics;
use llmctrl_control::experts::Solution;
use llmctrl_control::rollout::Trajectory;
use llmctrl_control::system::System;

pub fn print_outcome(
    sys: &dyn System,
    traj: &Trajectory,
    target: &[f64],
    metrics: &Metrics,
    expert: Option<&Solution>,
    as_json: bool,
) {
    if as_json {
        let obj = llmctrl_eval::outcome::outcome_json(sys, traj, target, metrics, expert);
        println!("{obj}");
        return;
    }
    if let Some(sol) = expert {
        print!("expert: {}", sol.method.name());
        if let Some(r) = sol.pmp_residual {
            print!(" (boundary residual {r:.2e})");
        }
        println!(", {} SQP iterations", sol.sqp_iterations);
    }
    let syms: Vec<&str> = sys.states().iter().map(|c| c.symbol.as_str()).collect();
    let csyms: Vec<&str> = sys.controls().iter().map(|c| c.symbol.as_str()).collect();
    println!(
        "{:>4} {:>8}  {:<36} {}",
        "step",
        "t [s]",
        syms.join(", "),
        csyms.join(", ")
    );
    for k in 0..=traj.steps() {
        let s: Vec<String> = traj.state(k).iter().map(|v| format!("{v:>9.4}")).collect();
        let a = if k < traj.steps() {
            traj.control(k)
                .iter()
                .map(|v| format!("{v:>8.3}"))
                .collect::<Vec<_>>()
                .join(" ")
        } else {
            String::new()
        };
        println!("{k:>4} {:>8.3}  {:<36} {a}", traj.times[k], s.join(" "));
    }
    let t: Vec<String> = target.iter().map(|v| format!("{v:.4}")).collect();
    println!("target: [{}]", t.join(", "));
    println!("cost J = {:.5}   final error = {:.3e}   effort = {:.4}   smoothness = {:.4}   convergence = {:.0} %", metrics.cost, metrics.final_error, metrics.effort, metrics.smoothness, 100.0 * metrics.convergence);
    if metrics.violations.is_empty() {
        println!("constraints: all satisfied");
    } else {
        println!("constraints: {} violation(s)", metrics.violations.len());
        for v in &metrics.violations {
            println!(
                "  {:?} {} at step {}: {:.4} is {:.4} outside its bound",
                v.kind, v.symbol, v.step, v.value, v.excess
            );
        }
    }
}
