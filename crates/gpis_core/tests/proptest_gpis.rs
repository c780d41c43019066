//! Property tests of the public GPIS API (issue 16, item 1): random training sets with
//! duplicate and collinear points (a coarse lattice), huge and tiny coordinates, all three
//! kernels. Invariants: fit returns a model or a documented error (never a panic), predictions
//! are finite, the latent variance lies in `[0, variance]` and at a training point below the
//! one-point posterior `v s / (v + s)`, the grid mean equals the point mean, the entropy fast
//! path equals the direct entropy, and every entropy lies between the noise floor
//! `k/2 ln(2 pi e noise)` and Hadamard's bound (the sum of the marginal entropies).

use gpis_core::{EntropyContext, Gp, GpisError, Kernel, KernelKind, PriorMean};
use proptest::prelude::*;

const CASES: u32 = 128;
const LN_2PI_E: f64 = 2.837_877_066_409_345_3;

#[derive(Debug, Clone)]
struct Case {
    kind: KernelKind,
    length_scale: f64,
    variance: f64,
    noise: f64,
    x: Vec<[f64; 3]>,
    y: Vec<f64>,
    q: Vec<[f64; 3]>,
}

fn lattice(scale: f64, offset: f64) -> impl Strategy<Value = [f64; 3]> {
    prop::array::uniform3(-3i32..=3).prop_map(move |p| p.map(|c| offset + c as f64 * scale))
}

fn case_strategy() -> impl Strategy<Value = Case> {
    (
        prop_oneof![
            Just(KernelKind::SquaredExponential),
            Just(KernelKind::Matern52),
            Just(KernelKind::ThinPlate)
        ],
        prop_oneof![Just(1e-4), Just(0.01), Just(0.03), Just(1.0)],
        prop_oneof![Just(0.0), Just(1e6), Just(-1e3)],
        prop_oneof![Just(0.02), Just(0.1), Just(1.0)],
        prop_oneof![Just(0.5), Just(2.0)],
        prop_oneof![Just(1e-6), Just(1e-3), Just(0.1)],
    )
        .prop_flat_map(|(kind, scale, offset, ls, variance, noise)| {
            (
                Just(kind),
                Just(ls),
                Just(variance),
                Just(noise),
                prop::collection::vec(lattice(scale, offset), 1..40),
                prop::collection::vec(-1.0f64..1.0, 40),
                prop::collection::vec(lattice(scale * 1.3, offset), 1..25),
            )
        })
        .prop_map(|(kind, length_scale, variance, noise, x, y, q)| {
            let y = y[..x.len()].to_vec();
            Case {
                kind,
                length_scale,
                variance,
                noise,
                x,
                y,
                q,
            }
        })
}

/// Largest distance between any two of the points `a` and `b` together.
fn diameter(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    let all: Vec<&[f64; 3]> = a.iter().chain(b).collect();
    let mut d2: f64 = 0.0;
    for (i, p) in all.iter().enumerate() {
        for q in &all[i + 1..] {
            d2 = d2.max((0..3).map(|k| (p[k] - q[k]).powi(2)).sum());
        }
    }
    d2.sqrt()
}

/// Fixed seed under CI (a failure there reproduces from the seed); random locally, so local
/// runs keep exploring. `PROPTEST_RNG_SEED` still overrides both.
fn config() -> ProptestConfig {
    let mut cfg = ProptestConfig::with_cases(CASES);
    if std::env::var_os("CI").is_some() && std::env::var_os("PROPTEST_RNG_SEED").is_none() {
        cfg.rng_seed = proptest::test_runner::RngSeed::Fixed(0x9e37_79b9_7f4a_7c15);
    }
    cfg.failure_persistence = None;
    cfg
}

fn fit(c: &Case) -> Result<Gp, GpisError> {
    let k = Kernel::new(c.kind, c.length_scale, c.variance)?;
    Gp::fit(k, c.noise, PriorMean::Zero, c.x.clone(), c.y.clone())
}

proptest! {
    #![proptest_config(config())]

    /// Fit is total; predictions are finite and variances in [0, variance]; at a training
    /// point the variance is below the one-point posterior.
    #[test]
    fn fit_and_predict_are_bounded(c in case_strategy()) {
        let gp = match fit(&c) {
            Ok(gp) => gp,
            // documented for kernels that are not PD (thin-plate with R < data diameter)
            Err(GpisError::NotPositiveDefinite { .. }) => {
                prop_assert!(c.kind == KernelKind::ThinPlate, "SE/Matern must be PD + noise");
                return Ok(());
            }
            Err(e) => return Err(TestCaseError::fail(format!("unexpected error {e}"))),
        };
        let (mean, var) = gp.predict(&c.q, true).unwrap();
        let (mean_only, _) = gp.predict(&c.q, false).unwrap();
        for i in 0..c.q.len() {
            prop_assert!(mean[i].is_finite() && var[i].is_finite());
            prop_assert!(var[i] >= 0.0 && var[i] <= c.variance * (1.0 + 1e-9), "var {}", var[i]);
            prop_assert!((mean[i] - mean_only[i]).abs() <= 1e-9 * (1.0 + mean[i].abs()));
        }
        let (_, var_x) = gp.predict(&c.x, true).unwrap();
        let one_point = c.variance * c.noise / (c.variance + c.noise);
        for v in var_x {
            prop_assert!(v <= one_point * (1.0 + 1e-6) + 1e-9 * c.variance + gp.jitter(),
                         "variance {} at a training point above {}", v, one_point);
        }
        prop_assert!(gp.log_marginal_likelihood().is_finite());
        prop_assert!(gp.log_marginal_likelihood_gradient().iter().all(|g| g.is_finite()));
        let grad = gp.mean_gradient(&c.q).unwrap();
        prop_assert!(grad.iter().flatten().all(|g| g.is_finite()));
    }

    /// The grid mean (separable GEMM for SE) equals the pointwise mean.
    #[test]
    fn grid_mean_equals_point_mean(c in case_strategy(), nx in 1usize..5, ny in 1usize..5,
                                   nz in 1usize..5) {
        let Ok(gp) = fit(&c) else { return Ok(()); };
        let lo = c.x[0];
        let h = c.length_scale * 0.37;
        let axes: Vec<Vec<f64>> = [nx, ny, nz].iter().enumerate()
            .map(|(d, &n)| (0..n).map(|i| lo[d] + h * (i as f64 - 1.0)).collect())
            .collect();
        let grid = gp.mean_on_grid([&axes[0], &axes[1], &axes[2]]).unwrap();
        let mut pts = Vec::new();
        for &x in &axes[0] { for &y in &axes[1] { for &z in &axes[2] { pts.push([x, y, z]); } } }
        let (mean, _) = gp.predict(&pts, false).unwrap();
        let scale: f64 = gp.alpha().iter().map(|a| a.abs()).sum::<f64>() * c.variance + 1e-12;
        for (g, m) in grid.iter().zip(&mean) {
            prop_assert!((g - m).abs() <= 1e-9 * scale, "grid {} vs point {}", g, m);
        }
    }

    /// Entropy: context == direct, duplicates count once, and noise floor <= H <= Hadamard.
    #[test]
    fn entropy_is_consistent_and_bounded(c in case_strategy(),
                                         picks in prop::collection::vec(0usize..25, 0..12)) {
        let Ok(gp) = fit(&c) else { return Ok(()); };
        let ctx = EntropyContext::new(&gp, &c.q).unwrap();
        let idx: Vec<i64> = picks.iter().map(|&p| (p % c.q.len()) as i64).collect();
        let mut set: Vec<usize> = idx.iter().map(|&i| i as usize).collect();
        set.sort_unstable();
        set.dedup();
        let k = set.len() as f64;
        let pts: Vec<[f64; 3]> = set.iter().map(|&i| c.q[i]).collect();
        // The thin-plate kernel is a covariance only while R >= the largest distance between
        // the points involved (training and queried); beyond that the joint prior is indefinite
        // and a NotPositiveDefinite error is the documented answer, so no bound applies.
        if c.kind == KernelKind::ThinPlate && diameter(&c.x, &pts) > c.length_scale {
            match ctx.entropy(&idx) {
                Ok(h) => prop_assert!(h.is_finite()),
                Err(GpisError::NotPositiveDefinite { .. }) => {}
                Err(e) => return Err(TestCaseError::fail(format!("unexpected error {e}"))),
            }
            return Ok(());
        }
        let h = match ctx.entropy(&idx) {
            Ok(h) => h,
            // duplicate candidate points make the submatrix singular up to the noise: the
            // noise keeps it PD, so this must not happen
            Err(e) => return Err(TestCaseError::fail(format!("entropy failed: {e}"))),
        };
        let direct = gp.conditional_entropy(&pts).unwrap();
        prop_assert!(h.is_finite());
        prop_assert!((h - direct).abs() <= 1e-8 * (1.0 + h.abs()), "{} vs {}", h, direct);
        let dup: Vec<i64> = idx.iter().chain(idx.iter()).copied().collect();
        prop_assert_eq!(ctx.entropy(&dup).unwrap(), h);
        let floor = 0.5 * k * (LN_2PI_E + c.noise.ln());
        let (_, var) = gp.predict(&pts, true).unwrap();
        let hadamard: f64 = var.iter().map(|v| 0.5 * (LN_2PI_E + (v + c.noise).ln())).sum();
        let tol = 1e-6 * (1.0 + k);
        prop_assert!(h >= floor - tol, "entropy {} below the noise floor {}", h, floor);
        prop_assert!(h <= hadamard + tol, "entropy {} above Hadamard's bound {}", h, hadamard);
        let many = ctx.entropy_many(&[idx.clone(), vec![]]).unwrap();
        prop_assert_eq!(many[0], h);
        prop_assert_eq!(many[1], 0.0);
    }

    /// Bad inputs are errors naming the argument, never panics.
    #[test]
    fn bad_inputs_are_errors(bad in prop_oneof![Just(f64::NAN), Just(f64::INFINITY),
                                                Just(-1.0), Just(0.0)]) {
        let x = vec![[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]];
        let e = Kernel::new(KernelKind::SquaredExponential, bad, 1.0).unwrap_err();
        prop_assert!(e.to_string().contains("length_scale"));
        let k = Kernel::se(0.1, 1.0).unwrap();
        let e = Gp::fit(k, bad, PriorMean::Zero, x.clone(), vec![0.0, 0.0]).unwrap_err();
        prop_assert!(e.to_string().contains("noise"));
        let gp = Gp::fit(k, 0.1, PriorMean::Zero, x.clone(), vec![0.0, 1.0]).unwrap();
        if !bad.is_finite() {
            let e = gp.predict(&[[bad, 0.0, 0.0]], true).unwrap_err();
            prop_assert!(e.to_string().contains("query"));
            let e = Gp::fit(k, 0.1, PriorMean::Zero, x.clone(), vec![bad, 0.0]).unwrap_err();
            prop_assert!(e.to_string().contains("values"));
            prop_assert!(EntropyContext::new(&gp, &[[0.0, bad, 0.0]]).is_err());
        }
        prop_assert!(Gp::fit(k, 0.1, PriorMean::Zero, vec![], vec![]).is_err());
        prop_assert!(Gp::fit(k, 0.1, PriorMean::Zero, x, vec![0.0]).is_err());
        let ctx = EntropyContext::new(&gp, &[[0.0, 0.0, 0.0]]).unwrap();
        prop_assert!(ctx.entropy(&[1]).is_err() && ctx.entropy(&[-1]).is_err());
    }
}
