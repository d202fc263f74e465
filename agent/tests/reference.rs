//! Numbers of the authors' formulation (their units: Mm, Mm/s, MN), recomputed from their
//! definitions: the sampled model, the reference orbit, and the cost at the t = 0 warm start.

use dyncoop_agent::kinds::{satellites, synced_candidates};
use dyncoop_protocol::Scenario;
use nalgebra::SVector;

fn scenario() -> Scenario {
    Scenario::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/satellites.toml"),
    )
    .unwrap()
}

/// One RK4 step of h = 120 s from the reference orbit, in the authors' units. Our model
/// integrates in SI and converts, so agreement to ~1e-12 relative shows the scaling is theirs.
#[test]
fn sampled_model_matches_reference_units_works() {
    let setup = satellites::setup(&scenario());
    assert!((satellites::reference_radius(&scenario()) / 1e6 - 6.84823395327398).abs() < 1e-12);
    let w0 = 1.114039948081487e-3;
    let x = SVector::from([0.0, 0.0, 0.0, w0]);
    let cases: [([f64; 2], [f64; 4]); 2] = [
        (
            [2.37e-7, 0.0],
            [
                8.519293251541e-6,
                0.133684682734086,
                1.41776442905e-7,
                1.1140371763259e-3,
            ],
        ),
        (
            [0.0, 2.37e-7],
            [
                7.604026502252e-7,
                0.133686032216427,
                1.89817819279e-8,
                1.1140604651573e-3,
            ],
        ),
    ];
    for (u, want) in cases {
        let got = setup.model.step(&x, &SVector::from(u));
        for k in 0..4 {
            let scale = want[k].abs().max(1e-12);
            assert!(
                (got[k] - want[k]).abs() <= 1e-9 * scale,
                "u {u:?}, component {k}: {} vs {}",
                got[k],
                want[k]
            );
        }
    }
}

/// At the t = 0 warm start (coasting, reference = first period of it, copies equal to the
/// owners' outputs) the authors' cost is tracking ≈ 0, change 0 and cooperation
/// 0.5 Σ_i |N_i|² · 47 · (20°)² = 40.08765244393084.
#[test]
fn warm_start_cost_matches_reference_works() {
    let s = scenario();
    let setup = satellites::setup(&s);
    let solvers = setup.solvers(&s, 0);
    let x0 = setup.initial_states(&s);
    let cands = synced_candidates(&solvers, &x0);
    let mut total = [0.0; 3];
    for (i, v) in solvers.iter().enumerate() {
        let c = v.nlp(0, &x0[i]).cost_parts(&cands[i]);
        for k in 0..3 {
            total[k] += c[k];
        }
    }
    // Not exactly 0: the file's initial states are printed to 15 digits, so the coasting
    // prediction drifts from the periodic reference by ~3e-8 rad over three periods
    // (observed 1.5e-11).
    assert!(total[0].abs() < 1e-9, "tracking {}", total[0]);
    assert_eq!(total[2], 0.0);
    assert!(
        (total[1] - 40.08765244393084).abs() < 1e-9,
        "cooperation {}",
        total[1]
    );
}
