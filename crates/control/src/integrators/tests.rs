use super::*;

fn harmonic(_t: f64, y: &[f64], dy: &mut [f64]) {
    dy[0] = y[1];
    dy[1] = -y[0];
}

#[test]
fn dopri5_matches_the_harmonic_oscillator_to_tolerance() {
    let tol = Tolerances::default();
    let mut ws = Workspace::new(2);
    let mut y = [1.0, 0.0];
    dopri5(harmonic, 0.0, 10.0, &mut y, &mut ws, &tol, |_, _, _| {}).unwrap();
    assert!((y[0] - 10f64.cos()).abs() < 1e-7, "{}", y[0] - 10f64.cos());
    assert!((y[1] + 10f64.sin()).abs() < 1e-7);
}

#[test]
fn dopri5_lands_exactly_on_the_end_time() {
    let tol = Tolerances::default();
    let mut ws = Workspace::new(2);
    let mut y = [1.0, 0.0];
    let mut last_t = 0.0;
    dopri5(harmonic, 0.0, 0.37, &mut y, &mut ws, &tol, |t, _, _| {
        last_t = t
    })
    .unwrap();
    assert_eq!(last_t, 0.37);
}

#[test]
fn adaptive_error_shrinks_with_tolerance() {
    // The global error of a tolerance-controlled method scales roughly like tol.
    let mut errs = Vec::new();
    for rtol in [1e-4, 1e-6, 1e-8, 1e-10] {
        let tol = Tolerances {
            rtol,
            atol: rtol * 1e-2,
            ..Tolerances::default()
        };
        let mut ws = Workspace::new(2);
        let mut y = [1.0, 0.0];
        dopri5(harmonic, 0.0, 5.0, &mut y, &mut ws, &tol, |_, _, _| {}).unwrap();
        errs.push((y[0] - 5f64.cos()).abs().max((y[1] + 5f64.sin()).abs()));
    }
    for w in errs.windows(2) {
        assert!(w[1] < w[0] * 0.1, "errors {errs:?}");
    }
    assert!(errs[3] < 1e-8);
}

/// Runs `steps` fixed steps of the 5th-order DOPRI solution (error control off).
fn dopri5_fixed(steps: usize) -> f64 {
    let tol = Tolerances {
        rtol: 1e10,
        atol: 1e10,
        ..Tolerances::default()
    };
    let mut ws = Workspace::new(2);
    let mut y = [1.0, 0.0];
    let h = 2.0 / steps as f64;
    let mut f = harmonic;
    for k in 0..steps {
        let t = k as f64 * h;
        f(t, &y, &mut ws.k[0]);
        dopri5_step(&mut f, t, h, &y.clone(), &mut ws, &tol);
        y.copy_from_slice(&ws.y_new);
    }
    (y[0] - 2f64.cos()).hypot(y[1] + 2f64.sin())
}

fn observed_order(err: impl Fn(usize) -> f64) -> f64 {
    let (e1, e2) = (err(20), err(40));
    (e1 / e2).log2()
}

#[test]
fn convergence_orders_are_five_four_and_one() {
    let p5 = observed_order(dopri5_fixed);
    assert!((p5 - 5.0).abs() < 0.3, "DOPRI5 order {p5}");
    let tol = Tolerances::default();
    let rk4_err = |n: usize| {
        let mut ws = Workspace::new(2);
        let mut y = [1.0, 0.0];
        rk4(harmonic, 0.0, 2.0, n, &mut y, &mut ws, &tol, |_, _, _| {}).unwrap();
        (y[0] - 2f64.cos()).abs()
    };
    let p4 = observed_order(rk4_err);
    assert!((p4 - 4.0).abs() < 0.2, "RK4 order {p4}");
    let euler_err = |n: usize| {
        let mut ws = Workspace::new(2);
        let mut y = [1.0, 0.0];
        euler(
            harmonic,
            0.0,
            2.0,
            n * 10,
            &mut y,
            &mut ws,
            &tol,
            |_, _, _| {},
        )
        .unwrap();
        (y[0] - 2f64.cos()).abs()
    };
    let p1 = observed_order(euler_err);
    assert!((p1 - 1.0).abs() < 0.15, "Euler order {p1}");
}

#[test]
fn finite_time_blow_up_is_reported_not_returned() {
    // y' = y², y(0) = 1 blows up at t = 1.
    let tol = Tolerances::default();
    let mut ws = Workspace::new(1);
    let mut y = [1.0];
    let res = dopri5(
        |_, y, dy| dy[0] = y[0] * y[0],
        0.0,
        2.0,
        &mut y,
        &mut ws,
        &tol,
        |_, _, _| {},
    );
    match res {
        Err(IntegrationError::Diverged { t, .. }) => assert!(t < 1.0 && t > 0.99),
        Err(IntegrationError::StepSizeUnderflow { t, .. }) => assert!(t < 1.0 && t > 0.99),
        other => panic!("expected divergence, got {other:?}"),
    }
}

#[test]
fn nan_dynamics_are_reported() {
    let tol = Tolerances::default();
    let mut ws = Workspace::new(1);
    let mut y = [1.0];
    let res = dopri5(
        |_, _, dy| dy[0] = f64::NAN,
        0.0,
        1.0,
        &mut y,
        &mut ws,
        &tol,
        |_, _, _| {},
    );
    assert!(
        matches!(res, Err(IntegrationError::NonFinite { .. })),
        "{res:?}"
    );
    let res = rk4(
        |_, _, dy| dy[0] = f64::NAN,
        0.0,
        1.0,
        4,
        &mut y,
        &mut ws,
        &tol,
        |_, _, _| {},
    );
    assert!(
        matches!(res, Err(IntegrationError::NonFinite { .. })),
        "{res:?}"
    );
}
