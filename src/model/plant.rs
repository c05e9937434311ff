//! Plants `q̇ = g(q) + f(q) u` (Eq. 1): the paper's linear plant f0 and rotation plant (Eq. 17),
//! fixed-step RK4 integration, and right inverses for prewired command connections (Eq. 14).

use super::error::{check_vector, ModelError};
use nalgebra::DMatrix;

/// A controlled plant `q̇ = g(q) + f(q) u` with q ∈ R^n and u ∈ R^m (m ≥ n for a redundant plant).
pub trait Plant: Send + Sync {
    /// State dimension n.
    fn dim(&self) -> usize;
    /// Control dimension m.
    fn controls(&self) -> usize;
    /// The drift g(q) into `out` (length n).
    fn drift(&self, q: &[f64], out: &mut [f64]);
    /// The control gain f(q) into `out` (n × m).
    fn gain(&self, q: &[f64], out: &mut DMatrix<f64>);
    /// A short description (kind and parameters) for metadata and logs.
    fn describe(&self) -> String;

    /// True when g ≡ 0 (the paper's examples): then Eq. 15 is exact for linear combinations.
    fn driftless(&self) -> bool {
        false
    }

    /// q̇ = g(q) + f(q) u into `out`.
    fn velocity(&self, q: &[f64], u: &[f64], out: &mut [f64]) {
        let mut f = DMatrix::zeros(self.dim(), self.controls());
        self.gain(q, &mut f);
        self.drift(q, out);
        for r in 0..self.dim() {
            for c in 0..self.controls() {
                out[r] += f[(r, c)] * u[c];
            }
        }
    }
}

/// The paper's f0: controls that alone move the plant north, east, south and west... in the
/// printed order: `[[1,0,-1,0],[0,1,0,-1]]`.
pub fn f0() -> DMatrix<f64> {
    DMatrix::from_row_slice(2, 4, &[1.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, -1.0])
}

/// `q̇ = F u` with a constant n × m matrix F.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearPlant {
    f: DMatrix<f64>,
}

impl LinearPlant {
    /// A linear plant with gain `f` (n × m, full row rank so every direction is reachable).
    pub fn new(f: DMatrix<f64>) -> Result<Self, ModelError> {
        if f.nrows() == 0 || f.ncols() == 0 {
            return Err(ModelError::invalid("plant gain", "empty matrix"));
        }
        if f.iter().any(|x| !x.is_finite()) {
            return Err(ModelError::invalid("plant gain", "non-finite entry"));
        }
        // full row rank relative to the gain's own scale: a gain of 1e-12 f0 is as reachable
        // as f0
        let full = f.ncols() >= f.nrows() && {
            let sv = f.clone().svd(false, false).singular_values;
            let top = sv.iter().cloned().fold(0.0, f64::max);
            top > 0.0 && sv.iter().filter(|&&s| s > 1e-9 * top).count() >= f.nrows()
        };
        if !full {
            return Err(ModelError::invalid(
                "plant gain",
                format!(
                    "the {}x{} matrix does not have full row rank: some directions cannot be reached",
                    f.nrows(),
                    f.ncols()
                ),
            ));
        }
        Ok(LinearPlant { f })
    }

    /// From `n` and row-major entries (`m = entries / n`).
    pub fn from_rows(n: usize, m: usize, entries: &[f64]) -> Result<Self, ModelError> {
        check_vector("plant gain", entries, n * m)?;
        LinearPlant::new(DMatrix::from_row_slice(n, m, entries))
    }

    /// The paper's linear plant f0.
    pub fn paper() -> Self {
        LinearPlant { f: f0() }
    }

    /// The gain matrix.
    pub fn matrix(&self) -> &DMatrix<f64> {
        &self.f
    }
}

impl Plant for LinearPlant {
    fn dim(&self) -> usize {
        self.f.nrows()
    }
    fn controls(&self) -> usize {
        self.f.ncols()
    }
    fn drift(&self, _q: &[f64], out: &mut [f64]) {
        out.fill(0.0);
    }
    fn gain(&self, _q: &[f64], out: &mut DMatrix<f64>) {
        out.copy_from(&self.f);
    }
    fn describe(&self) -> String {
        format!(
            "linear {}x{} {:?}",
            self.f.nrows(),
            self.f.ncols(),
            self.f.transpose().as_slice()
        )
    }
    fn driftless(&self) -> bool {
        true
    }
}

/// The paper's nonlinear plant (Eq. 17): `f(q) = R(α(q)) f0` with `α = 2 α_max (0.5 − d)` inside the
/// circle of radius 0.5 around (0.5, 0.5) (d the distance to its centre) and 0 outside.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotationPlant {
    alpha_max: f64,
}

impl RotationPlant {
    /// The rotation plant with the given α_max (the paper uses π/2).
    pub fn new(alpha_max: f64) -> Result<Self, ModelError> {
        if !alpha_max.is_finite() || alpha_max.abs() > 100.0 {
            return Err(ModelError::invalid(
                "alpha_max",
                format!("{alpha_max} is not a finite angle"),
            ));
        }
        Ok(RotationPlant { alpha_max })
    }

    /// α_max.
    pub fn alpha_max(&self) -> f64 {
        self.alpha_max
    }

    /// The rotation angle α(q).
    pub fn alpha(&self, q: &[f64]) -> f64 {
        let d = ((q[0] - 0.5).powi(2) + (q[1] - 0.5).powi(2)).sqrt();
        if d < 0.5 {
            2.0 * self.alpha_max * (0.5 - d)
        } else {
            0.0
        }
    }
}

impl Plant for RotationPlant {
    fn dim(&self) -> usize {
        2
    }
    fn controls(&self) -> usize {
        4
    }
    fn drift(&self, _q: &[f64], out: &mut [f64]) {
        out.fill(0.0);
    }
    fn gain(&self, q: &[f64], out: &mut DMatrix<f64>) {
        let (s, c) = self.alpha(q).sin_cos();
        // R(α) f0 = [[c, -s, -c, s], [s, c, -s, -c]]
        out.copy_from_slice(&[c, s, -s, c, -c, -s, s, -c]);
    }
    fn describe(&self) -> String {
        format!("rotation alpha_max={}", self.alpha_max)
    }
    fn driftless(&self) -> bool {
        true
    }
}

/// One classical RK4 step of length `dt` with the control held constant.
pub fn rk4_step(plant: &dyn Plant, q: &[f64], u: &[f64], dt: f64, out: &mut [f64]) {
    let n = q.len();
    let mut k = [vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]];
    let mut tmp = vec![0.0; n];
    plant.velocity(q, u, &mut k[0]);
    for (stage, scale) in [(1usize, 0.5), (2, 0.5), (3, 1.0)] {
        for a in 0..n {
            tmp[a] = q[a] + scale * dt * k[stage - 1][a];
        }
        let (done, rest) = k.split_at_mut(stage);
        let _ = done;
        plant.velocity(&tmp, u, &mut rest[0]);
    }
    for a in 0..n {
        out[a] = q[a] + dt / 6.0 * (k[0][a] + 2.0 * k[1][a] + 2.0 * k[2][a] + k[3][a]);
    }
}

/// The minimum-norm right inverse `f⁺` of an n × m gain (the Moore–Penrose pseudo-inverse; for a
/// full-row-rank f, `f f⁺ = I`).
pub fn right_inverse(f: &DMatrix<f64>) -> DMatrix<f64> {
    f.clone()
        .pseudo_inverse(1e-12)
        .unwrap_or_else(|_| DMatrix::zeros(f.ncols(), f.nrows()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_plant_rotates_f0() {
        let p = RotationPlant::new(std::f64::consts::FRAC_PI_2).unwrap();
        let mut f = DMatrix::zeros(2, 4);
        p.gain(&[0.5, 0.5], &mut f);
        // at the centre alpha = pi/2: control 1 (east in f0) moves north
        assert!((f[(0, 0)]).abs() < 1e-12 && (f[(1, 0)] - 1.0).abs() < 1e-12);
        p.gain(&[0.95, 0.95], &mut f);
        assert_eq!(f, f0());
        assert!((p.alpha(&[0.5, 0.25]) - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
    }

    #[test]
    fn rk4_is_exact_for_constant_speed_and_inverse_is_minimum_norm() {
        let p = LinearPlant::paper();
        let mut out = [0.0; 2];
        rk4_step(&p, &[0.1, 0.2], &[1.0, 0.0, 0.0, 0.5], 0.1, &mut out);
        assert!((out[0] - 0.2).abs() < 1e-12 && (out[1] - 0.15).abs() < 1e-12);
        let pinv = right_inverse(&f0());
        let id = f0() * &pinv;
        assert!((id - DMatrix::identity(2, 2)).norm() < 1e-12);
        // minimum norm: orthogonal to the null space (1,1,1,1)
        let u = &pinv * nalgebra::DVector::from_vec(vec![1.0, 0.0]);
        assert!((u.sum()).abs() < 1e-12);
        assert!((u[0] - 0.5).abs() < 1e-12 && (u[2] + 0.5).abs() < 1e-12);
    }

    #[test]
    fn rank_deficient_gain_is_refused() {
        assert!(LinearPlant::from_rows(2, 2, &[1.0, 2.0, 2.0, 4.0]).is_err());
        assert!(LinearPlant::from_rows(2, 2, &[1.0, 0.0, 0.0]).is_err());
        assert!(LinearPlant::from_rows(2, 1, &[1.0, 0.0]).is_err());
        assert!(RotationPlant::new(f64::INFINITY).is_err());
    }
}
