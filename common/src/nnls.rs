//! Non-negative least squares on normal equations (Lawson–Hanson active set, in the
//! Gram-matrix form of Bro & de Jong's FNNLS), used to fit constrained hysteresis weights.

use nalgebra::{DMatrix, DVector};

/// Minimises `½ θᵀ G θ − hᵀ θ` subject to `θ ≥ 0`, where `G = AᵀA` and `h = Aᵀb` of the
/// least-squares problem `min ‖Aθ − b‖²`. Columns are scaled to unit norm internally, so the
/// result is independent of the regressors' units. Columns that are identically zero get 0.
pub fn nnls_gram(g: &DMatrix<f64>, h: &DVector<f64>) -> DVector<f64> {
    nnls_gram_warm(g, h, None).0
}

/// [`nnls_gram`] started from a guess of the positive set (a neighbouring problem's, as
/// returned here): the guess is pruned to a feasible point, then the active-set iteration runs
/// as usual, so the result is the same; only the number of iterations changes.
pub fn nnls_gram_warm(
    g: &DMatrix<f64>,
    h: &DVector<f64>,
    start: Option<&[bool]>,
) -> (DVector<f64>, Vec<bool>) {
    let p = h.len();
    assert_eq!(
        g.shape(),
        (p, p),
        "Gram matrix and right-hand side disagree in size"
    );
    let scale: Vec<f64> = (0..p)
        .map(|i| {
            let d = g[(i, i)];
            if d > 0.0 && d.is_finite() {
                1.0 / d.sqrt()
            } else {
                0.0
            }
        })
        .collect();
    let gs = DMatrix::from_fn(p, p, |i, j| g[(i, j)] * scale[i] * scale[j]);
    let hs = DVector::from_fn(p, |i, _| h[i] * scale[i]);
    let usable: Vec<bool> = scale.iter().map(|&s| s > 0.0).collect();
    let tol = 1e-12 * hs.amax().max(1e-300);

    let mut x = DVector::<f64>::zeros(p);
    let mut passive = vec![false; p];
    if let Some(start) = start.filter(|s| s.len() == p) {
        for i in 0..p {
            passive[i] = start[i] && usable[i];
        }
        // Drop the guessed variables that come out non-positive until the rest are positive.
        while passive.iter().any(|&b| b) {
            let s = solve_passive(&gs, &hs, &passive);
            let bad: Vec<usize> = (0..p).filter(|&i| passive[i] && s[i] <= 0.0).collect();
            if bad.is_empty() {
                x = s;
                break;
            }
            for i in bad {
                passive[i] = false;
            }
        }
    }
    let max_iter = 5 * p + 10;
    for _ in 0..max_iter {
        let w = &hs - &gs * &x;
        let next = (0..p)
            .filter(|&i| usable[i] && !passive[i] && w[i] > tol)
            .max_by(|&a, &b| w[a].total_cmp(&w[b]));
        let Some(j) = next else { break };
        passive[j] = true;
        let mut added_ok = false;
        for _ in 0..max_iter {
            let s = solve_passive(&gs, &hs, &passive);
            let all_positive = (0..p).filter(|&i| passive[i]).all(|i| s[i] > 0.0);
            if all_positive {
                x = s;
                added_ok = true;
                break;
            }
            // Step back to the boundary of the feasible set and release the variables on it.
            let mut alpha = f64::INFINITY;
            for i in (0..p).filter(|&i| passive[i] && s[i] <= 0.0) {
                let a = x[i] / (x[i] - s[i]);
                if a < alpha {
                    alpha = a;
                }
            }
            if !alpha.is_finite() {
                alpha = 0.0;
            }
            x += alpha * (&s - &x);
            for i in 0..p {
                if passive[i] && x[i] <= 1e-15 {
                    passive[i] = false;
                    x[i] = 0.0;
                }
            }
        }
        if !added_ok {
            break;
        }
    }
    (DVector::from_fn(p, |i, _| x[i] * scale[i]), passive)
}

/// Solves the unconstrained problem restricted to the passive set; zeros elsewhere.
fn solve_passive(g: &DMatrix<f64>, h: &DVector<f64>, passive: &[bool]) -> DVector<f64> {
    let idx: Vec<usize> = (0..passive.len()).filter(|&i| passive[i]).collect();
    let k = idx.len();
    let mut sub = DMatrix::from_fn(k, k, |a, b| g[(idx[a], idx[b])]);
    let rhs = DVector::from_fn(k, |a, _| h[idx[a]]);
    let sol = match sub.clone().cholesky() {
        Some(c) => c.solve(&rhs),
        None => {
            // Nearly collinear regressors: a tiny ridge keeps the step defined.
            let ridge = 1e-10 * (0..k).map(|i| sub[(i, i)]).sum::<f64>().max(1e-300);
            for i in 0..k {
                sub[(i, i)] += ridge;
            }
            match sub.clone().cholesky() {
                Some(c) => c.solve(&rhs),
                None => sub.svd(true, true).solve(&rhs, 1e-14).unwrap_or(rhs),
            }
        }
    };
    let mut out = DVector::zeros(passive.len());
    for (a, &i) in idx.iter().enumerate() {
        out[i] = sol[a];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gram(a: &DMatrix<f64>, b: &DVector<f64>) -> (DMatrix<f64>, DVector<f64>) {
        (a.transpose() * a, a.transpose() * b)
    }

    #[test]
    fn recovers_a_positive_solution_exactly() {
        let a = DMatrix::from_row_slice(4, 3, &[1., 0., 2., 0., 1., 1., 1., 1., 0., 2., 1., 1.]);
        let truth = DVector::from_vec(vec![0.5, 2.0, 1.5]);
        let b = &a * &truth;
        let (g, h) = gram(&a, &b);
        let x = nnls_gram(&g, &h);
        assert!((x - truth).amax() < 1e-9);
    }

    #[test]
    fn clamps_negative_components_and_satisfies_kkt() {
        let a = DMatrix::from_row_slice(3, 2, &[1., 0., 0., 1., 1., 1.]);
        let b = DVector::from_vec(vec![1.0, -2.0, -0.5]);
        let (g, h) = gram(&a, &b);
        let x = nnls_gram(&g, &h);
        assert!(x.iter().all(|&v| v >= 0.0));
        // KKT: gradient w = h − Gx is ≤ 0 where x = 0 and ≈ 0 where x > 0.
        let w = &h - &g * &x;
        for i in 0..2 {
            if x[i] > 0.0 {
                assert!(w[i].abs() < 1e-9);
            } else {
                assert!(w[i] <= 1e-9);
            }
        }
        assert!((x[0] - 0.25).abs() < 1e-9 && x[1] == 0.0, "{x}");
    }

    #[test]
    fn a_warm_start_gives_the_same_solution() {
        // A full-rank problem (a unique solution) with some constraints active.
        let a = DMatrix::from_fn(12, 6, |i, j| ((i as f64 + 1.0) * (j as f64 + 1.3)).sin());
        let b = DVector::from_fn(12, |i, _| (i as f64 * 0.7).sin());
        let (g, h) = gram(&a, &b);
        let cold = nnls_gram(&g, &h);
        assert!(cold.iter().any(|&v| v == 0.0) && cold.iter().any(|&v| v > 0.0));
        for guess in [
            vec![true; 6],
            vec![false; 6],
            vec![true, false, true, false, true, false],
        ] {
            let (warm, support) = nnls_gram_warm(&g, &h, Some(&guess));
            assert!((&warm - &cold).amax() < 1e-9, "{warm} vs {cold}");
            for i in 0..6 {
                assert_eq!(support[i], warm[i] > 0.0);
            }
        }
    }

    #[test]
    fn zero_columns_get_zero() {
        let a = DMatrix::from_row_slice(3, 2, &[1., 0., 2., 0., 3., 0.]);
        let b = DVector::from_vec(vec![1.0, 2.0, 3.0]);
        let (g, h) = gram(&a, &b);
        let x = nnls_gram(&g, &h);
        assert!((x[0] - 1.0).abs() < 1e-12 && x[1] == 0.0);
    }
}
