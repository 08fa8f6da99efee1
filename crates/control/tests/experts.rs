//! Experts against mathematics: literature values, optimality conditions, brute force.

use llmctrl_control::cost::CostWeights;
use llmctrl_control::experts::{self, pmp, Method};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_control::systems::{
    Detumbling, DoubleIntegrator, OrbitRaising, OrbitRaisingParams, VanDerPol,
};

#[test]
fn probe() {
    let di = DoubleIntegrator::default();
    let w = CostWeights::for_system(&di);
    let s = experts::solve(&di, &[0.5, -0.3], None, &w).unwrap();
    println!("DI J {}", s.metrics.cost);
    let vdp = VanDerPol::default();
    let t = std::time::Instant::now();
    let s = experts::solve(&vdp, &[0.8, -0.5], None, &w).unwrap();
    println!(
        "VDP J {} it {} {:?}",
        s.metrics.cost,
        s.sqp_iterations,
        t.elapsed()
    );
    for tf in [3.32, 4.0] {
        let o = OrbitRaising::new(OrbitRaisingParams {
            horizon_s: tf,
            ..Default::default()
        });
        let t = std::time::Instant::now();
        let p = pmp::orbit_pmp(&o, &[1.0, 0.0, 1.0]).unwrap();
        println!(
            "orbit pmp tf {tf}: r_f {} res {} {:?}",
            p.final_state[0],
            p.residual,
            t.elapsed()
        );
    }
    let o = OrbitRaising::default();
    let t = std::time::Instant::now();
    let s = experts::orbit_max_radius(&o, &[1.0, 0.0, 1.0]).unwrap();
    println!(
        "orbit zoh r_f {:?} it {} {:?} {:?}",
        s.final_state(),
        s.sqp_iterations,
        t.elapsed(),
        s.controls
    );
    let d = Detumbling::default();
    let wd = CostWeights::for_system(&d);
    let t = std::time::Instant::now();
    let s = experts::solve(&d, &[0.35, -0.52, 0.18], None, &wd).unwrap();
    println!(
        "detumble J {} res {:?} fe {} it {} {:?}",
        s.metrics.cost,
        s.pmp_residual,
        s.metrics.final_error,
        s.sqp_iterations,
        t.elapsed()
    );
}
