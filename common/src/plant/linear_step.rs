//! The RK4 integration of a linear second-order system as the affine map it is. For
//! `ẋ = v`, `v̇ = a0 + a1·x + a2·v` with the input `a0` held over a period, `n` RK4 sub-steps of
//! size `h` map `(x, v)` to `Φ·(x, v) + γ·a0`, with `Φ = Rⁿ`, `R = I + M + M²/2 + M³/6 + M⁴/24`,
//! `M = h·A`, and `γ` the sum of the held input's contributions. That is the same RK4 in real
//! arithmetic (rounding differs by an ulp or so): a period costs six products instead of `4n`
//! evaluations of the right-hand side in a dependent chain.

type Mat = [[f64; 2]; 2];

fn mul(a: &Mat, b: &Mat) -> Mat {
    let mut c = [[0.0; 2]; 2];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, cell) in row.iter_mut().enumerate() {
            *cell = a[i][0] * b[0][j] + a[i][1] * b[1][j];
        }
    }
    c
}

fn mul_vec(a: &Mat, v: [f64; 2]) -> [f64; 2] {
    [
        a[0][0] * v[0] + a[0][1] * v[1],
        a[1][0] * v[0] + a[1][1] * v[1],
    ]
}

/// `n` RK4 sub-steps of `ẋ = v, v̇ = a0 + a1 x + a2 v`, as one affine map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Rk4Map {
    phi: Mat,
    gamma: [f64; 2],
    a1: f64,
    a2: f64,
}

impl Rk4Map {
    pub(crate) fn new(a1: f64, a2: f64, h: f64, substeps: usize) -> Rk4Map {
        let m: Mat = [[0.0, h], [h * a1, h * a2]];
        let m2 = mul(&m, &m);
        let m3 = mul(&m2, &m);
        let m4 = mul(&m3, &m);
        let mut r = [[0.0; 2]; 2];
        let mut q = [0.0; 2];
        for i in 0..2 {
            let id = |j: usize| if i == j { 1.0 } else { 0.0 };
            for j in 0..2 {
                r[i][j] = id(j) + m[i][j] + m2[i][j] / 2.0 + m3[i][j] / 6.0 + m4[i][j] / 24.0;
            }
            // The held input enters as (0, a0): the second column of h(I + M/2 + M²/6 + M³/24).
            q[i] = h * (id(1) + m[i][1] / 2.0 + m2[i][1] / 6.0 + m3[i][1] / 24.0);
        }
        let mut phi: Mat = [[1.0, 0.0], [0.0, 1.0]];
        let mut gamma = [0.0; 2];
        for _ in 0..substeps.max(1) {
            let g = mul_vec(&r, gamma);
            gamma = [g[0] + q[0], g[1] + q[1]];
            phi = mul(&r, &phi);
        }
        Rk4Map { phi, gamma, a1, a2 }
    }

    /// The state after the period.
    #[inline]
    pub(crate) fn apply(&self, x: f64, v: f64, a0: f64) -> (f64, f64) {
        let p = &self.phi;
        (
            p[0][0] * x + p[0][1] * v + self.gamma[0] * a0,
            p[1][0] * x + p[1][1] * v + self.gamma[1] * a0,
        )
    }

    /// The right-hand side's acceleration at `(x, v)`.
    #[inline]
    pub(crate) fn acceleration(&self, x: f64, v: f64, a0: f64) -> f64 {
        a0 + self.a1 * x + self.a2 * v
    }
}

/// Explicit RK4 sub-steps of `ẋ = v, v̇ = acc(x, v)`: the reference the maps are tested against
/// and the integrator of the nonlinear cases.
pub(crate) fn rk4(
    x: &mut f64,
    v: &mut f64,
    dt_s: f64,
    substeps: usize,
    acc: impl Fn(f64, f64) -> f64,
) {
    let n = substeps.max(1);
    let h = dt_s / n as f64;
    for _ in 0..n {
        let (x0, v0) = (*x, *v);
        let (k1x, k1v) = (v0, acc(x0, v0));
        let (k2x, k2v) = (
            v0 + 0.5 * h * k1v,
            acc(x0 + 0.5 * h * k1x, v0 + 0.5 * h * k1v),
        );
        let (k3x, k3v) = (
            v0 + 0.5 * h * k2v,
            acc(x0 + 0.5 * h * k2x, v0 + 0.5 * h * k2v),
        );
        let (k4x, k4v) = (v0 + h * k3v, acc(x0 + h * k3x, v0 + h * k3v));
        *x = x0 + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x);
        *v = v0 + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_map_is_the_rk4_of_the_same_system() {
        // The stage in contact (stiff, light) and the master with the hand (soft, heavy).
        for (a1, a2, a0, dt, n) in [
            (-(2.5e5 + 300.0) / 0.06, -37.05 / 0.06, 220.0, 1e-4, 4),
            (-4.05 / 2e-4, -2.001 / 2e-4, 3.0, 1e-3, 10),
        ] {
            let map = Rk4Map::new(a1, a2, dt / n as f64, n);
            let (mut x, mut v) = (3e-5, -2e-3);
            let (mut y, mut w) = (x, v);
            for _ in 0..2000 {
                rk4(&mut x, &mut v, dt, n, |x, v| a0 + a1 * x + a2 * v);
                (y, w) = map.apply(y, w, a0);
                let scale = x.abs().max(1e-3 * v.abs());
                assert!((x - y).abs() <= 1e-12 * scale, "x {x} against {y}");
                assert!(
                    (v - w).abs() <= 1e-12 * v.abs().max(1e3 * scale),
                    "v {v} against {w}"
                );
            }
        }
    }
}
