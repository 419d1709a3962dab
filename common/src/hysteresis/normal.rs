//! The normal equations every stage of the fit solves: a non-negative least-squares problem
//! with a shift, an optional free intercept and a penalty, taken out of a Gram matrix.

use nalgebra::{DMatrix, DVector};

use crate::nnls::nnls_gram_warm;

/// Normal equations of a least-squares problem with an optional free intercept, in the
/// variables' own columns: `g = AᵀA`, `h = Aᵀt`, column sums `s`, target sum, row count.
pub(super) struct Normal {
    pub(super) g: DMatrix<f64>,
    pub(super) h: DVector<f64>,
    pub(super) s: DVector<f64>,
    pub(super) t_sum: f64,
    /// Weighted row count (the intercept's own Gram entry).
    pub(super) count: f64,
    pub(super) count_unweighted: f64,
}

impl Normal {
    pub(super) fn from_gram(g: &DMatrix<f64>, vars: &[usize], target: usize, one: usize) -> Normal {
        let k = vars.len();
        Normal {
            g: DMatrix::from_fn(k, k, |a, b| g[(vars[a], vars[b])]),
            h: DVector::from_fn(k, |a, _| g[(vars[a], target)]),
            s: DVector::from_fn(k, |a, _| g[(vars[a], one)]),
            t_sum: g[(target, one)],
            count: g[(one, one)],
            count_unweighted: g[(one, one)],
        }
    }

    /// Minimises `‖A(θ + shift) − t + intercept‖² + μ‖P(θ + shift)‖²` over `θ ≥ 0`; returns
    /// `θ + shift` and the intercept.
    /// `warm` carries the positive set from a neighbouring problem in and this one's out.
    pub(super) fn solve(
        &self,
        shift: &[f64],
        intercept: bool,
        penalty: &DMatrix<f64>,
        mu: f64,
        warm: &mut Option<Vec<bool>>,
    ) -> (Vec<f64>, f64) {
        let k = self.h.len();
        let sh = DVector::from_column_slice(shift);
        // The shifted target t − A·shift.
        let mut h = &self.h - &self.g * &sh;
        let mut t_sum = self.t_sum - self.s.dot(&sh);
        let mut g = self.g.clone();
        let n = self.count.max(1e-300);
        let mean = &self.s / n;
        if intercept {
            g -= n * &mean * mean.transpose();
            h -= n * (t_sum / n) * &mean;
        } else {
            t_sum = 0.0;
        }
        if mu > 0.0 {
            let ptp = penalty.transpose() * penalty;
            // The penalty acts on θ + shift: its gradient at the shift moves to the right side.
            h -= mu * &ptp * &sh;
            g += mu * ptp;
        }
        let (theta, support) = nnls_gram_warm(&g, &h, warm.as_deref());
        *warm = Some(support);
        let icpt = if intercept {
            (t_sum - theta.dot(&self.s)) / n
        } else {
            0.0
        };
        let out: Vec<f64> = (0..k).map(|i| theta[i] + shift[i]).collect();
        (out, icpt)
    }
}
