//! Rollout and expert throughput per system (issue 2's figures).
//!
//! `cargo bench -p llmctrl-control --bench control`; criterion runs on one thread, so the
//! figures are per core. Anchor: scipy's solve_ivp RK45 does a 10-step detumbling rollout at
//! rtol 1e-8 in 1.6 ms (../shared/peer-bench).

use criterion::{criterion_group, criterion_main, Criterion};
use llmctrl_control::cost::CostWeights;
use llmctrl_control::experts;
use llmctrl_control::integrators::Workspace;
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_control::systems::{by_name, FileSystem, NAMES};
use std::hint::black_box;

fn start(name: &str) -> Vec<f64> {
    match name {
        "orbit_raising" => vec![1.0, 0.0, 1.0],
        "detumbling" => vec![0.35, -0.52, 0.18],
        _ => vec![0.5, -0.3],
    }
}

fn rollouts(c: &mut Criterion) {
    let mut group = c.benchmark_group("zoh_rollout");
    for name in NAMES {
        let sys = by_name(name).unwrap();
        let s0 = start(name);
        let w = CostWeights::for_system(sys.as_ref());
        // Roll out the expert's own controls: the reference-controls case of the peer script.
        let controls = experts::solve(sys.as_ref(), &s0, None, &w)
            .unwrap()
            .controls;
        let sim = Simulator::default();
        let mut ws = Workspace::new(sys.state_dim());
        group.bench_function(name, |b| {
            b.iter(|| {
                sim.rollout_observed(
                    sys.as_ref(),
                    black_box(&s0),
                    black_box(&controls),
                    &mut ws,
                    |_, _, _| {},
                )
                .unwrap()
            })
        });
    }
    group.finish();
}

fn expert_solves(c: &mut Criterion) {
    let mut group = c.benchmark_group("expert_solve");
    group.sample_size(20);
    for name in NAMES {
        let sys = by_name(name).unwrap();
        let s0 = start(name);
        let w = CostWeights::for_system(sys.as_ref());
        group.bench_function(name, |b| {
            b.iter(|| experts::solve(sys.as_ref(), black_box(&s0), None, &w).unwrap())
        });
    }
    group.finish();
}

/// The expression evaluator against compiled Rust: the same detumbling rollout from
/// `examples/systems/detumbling.toml` and from `systems/detumbling.rs` (issue 17 asks for at
/// most 2x).
fn file_rollouts(c: &mut Criterion) {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../examples/systems/detumbling.toml"
    );
    let file = FileSystem::from_path(path).unwrap_or_else(|e| panic!("{e}"));
    let builtin = by_name("detumbling").unwrap();
    let s0 = start("detumbling");
    let w = CostWeights::for_system(builtin.as_ref());
    let controls = experts::solve(builtin.as_ref(), &s0, None, &w)
        .unwrap()
        .controls;
    let sim = Simulator::default();
    let mut group = c.benchmark_group("detumbling_rollout");
    let systems: [(&str, &dyn System); 2] = [("builtin", builtin.as_ref()), ("file", &file)];
    for (label, sys) in systems {
        let mut ws = Workspace::new(sys.state_dim());
        group.bench_function(label, |b| {
            b.iter(|| {
                sim.rollout_observed(
                    sys,
                    black_box(&s0),
                    black_box(&controls),
                    &mut ws,
                    |_, _, _| {},
                )
                .unwrap()
            })
        });
    }
    group.finish();
    let mut group = c.benchmark_group("detumbling_dynamics");
    let a = [0.5, -1.0, 2.0];
    for (label, sys) in systems {
        let mut ds = [0.0; 3];
        group.bench_function(label, |b| {
            b.iter(|| sys.dynamics(black_box(0.3), black_box(&s0), black_box(&a), &mut ds))
        });
    }
    group.finish();
}

criterion_group!(benches, rollouts, expert_solves, file_rollouts);
criterion_main!(benches);
