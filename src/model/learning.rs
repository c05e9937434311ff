//! Learning command connections from random motor babbling (Sec. 3.4).
//!
//! One sample: code the plant's state (start activities), apply a random control u for a short
//! time, code the resulting state (target activities), relax, and associate u with the interneurons
//! by their outputs. Four rules:
//!
//! - [`Rule::Hebbian`] (the `paper` preset's): Step 5 as printed, `Δu_ij = α_ij (s_i I_ij u − u_ij)`,
//!   with a rate per interneuron. An interneuron whose output `s_i I_ij` is zero takes no part in
//!   the association (Step 5 "weights by interneuron outputs"), so its rate is zero on that sample;
//!   under Robbins–Monro `α_ij = 1/(n0 + n_ij)`, `n_ij` the samples it took part in, and `u_ij` is
//!   exactly the average of `s_i I_ij u` over them, the paper's "time-averaged values of the
//!   learning samples"; a constant `α_ij = α` keeps a noise floor ∝ √α. The signed flow matters: a
//!   movement from j to i gives a negative `I_ij` and a control that points the other way, so
//!   both directions add up. The paper leaves the commands' *length* open (the field's scale is
//!   arbitrary; READING-NOTES question 2): the observed movement is associated by the same rule,
//!   `v_ij` the average of `s_i I_ij v`, and a command is used at the length that makes it move
//!   the plant by `g_ij` along the connection, `u_ij |g_ij| / (v_ij · ĝ_ij)`. That rescales each
//!   command by a positive number and leaves its direction, which is what the rule learned, as is.
//!
//! - [`Rule::Printed`]: the rule as printed, `Δu_ij = α (s_i I_ij u − u_ij)` for every interneuron.
//!   It pulls every command towards `s_i I_ij u`, including those whose interneuron is silent, so
//!   commands shrink towards zero away from recent samples and their scale follows the field's
//!   arbitrary scale (READING-NOTES question 2). Kept for comparison; `reproduce` measures it.
//! - [`Rule::Gated`]: an activity-gated running average. The gate of interneuron
//!   (i, j) is its rectified output `(s_i/s)·max(I_ij, 0)`, normalised by the sample's largest one;
//!   the command moves towards the control u, `Δu_ij = η a_ij (u − u_ij)`, and the observed velocity
//!   `v_ij` is averaged alongside it. With symmetric babbling the flow-weighted mean control
//!   `ū_ij` moves the plant, through f, along `g_ij` (READING-NOTES), so the command of Eq. 14 is
//!   recovered by *scale normalisation*: `u_ij = ū_ij · |g_ij| / (v̄_ij · ĝ_ij)`, which makes
//!   `f u_ij ≈ g_ij` without knowing f. With the Robbins–Monro schedule `η = 1/Σa` the average is
//!   exact; with a constant rate it keeps a noise floor ∝ √α and stays adaptive.
//! - [`Rule::Regression`] (the `engineered` preset's): the same gate, but each interneuron accumulates the
//!   Hebbian correlations of the control with the observed movement, `C_uv += a u vᵀ` and
//!   `C_vv += a v vᵀ`, and its command is the local least-squares inverse `u_ij = C_uv C_vv⁻¹ g_ij`. Regressing u on the movement is unbiased where the average is
//!   not: near walls and obstacles, movements that would leave free space are rejected, which skews
//!   the mean control inwards (Fig. 7 showed it as crooked commands along the border), but not the
//!   control *given* the movement. For isotropic babbling on a linear plant it recovers exactly the
//!   minimum-norm right inverse of Eq. 14 (measured: relative error 1e-7); on the rotation plant
//!   the inverse varies across a receptive field and the fit averages it. An affine fit
//!   `(v, 1)` would absorb a drift g(q), but measured on the rotation plant its intercept
//!   extrapolates badly from the gated half-space of movements (mean error 0.93 against 0.04), so
//!   the fit is linear: like Eq. 15 itself, it assumes g = 0 (READING-NOTES question 3). The
//!   Robbins–Monro schedule sums (exact weighted least squares); a constant rate forgets
//!   exponentially, which keeps the commands adaptive.

use super::coding::CoarseCoder;
use super::control::{CommandConnections, CommandTable};
use super::error::ModelError;
use super::field::{equilibrium, ExternalFlow};
use super::freespace::FreeSpace;
use super::grid::Discretization;
use super::interneuron::{InterneuronOutputs, Rectification};
use super::obstacles::Obstacles;
use super::plant::{rk4_step, Plant};
use super::relax::{RelaxOptions, Relaxation};
use super::rng::Rng;
use nalgebra::DMatrix;

/// The learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Schedule {
    /// A constant rate α ∈ (0, 1).
    Constant {
        /// The rate.
        alpha: f64,
    },
    /// Robbins–Monro: `η_n = 1 / (n0 + Σ gates)` per interneuron, the exact running average.
    RobbinsMonro {
        /// Prior weight (0 = pure average).
        n0: f64,
    },
}

/// The Hebbian rule variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// Sec. 3.4's rule with a rate per interneuron, `Δu_ij = α_ij (s_i I_ij u − u_ij)` for the
    /// interneurons that take part in a sample (see the module docs).
    Hebbian,
    /// `Δu_ij = α (s_i I_ij u − u_ij)` for every interneuron with one global rate.
    Printed,
    /// Activity-gated running average with scale normalisation.
    Gated,
    /// Activity-gated correlation of controls with observed movements (a local least-squares
    /// inverse, see the module docs).
    Regression,
}

/// Settings of a babbling run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearnConfig {
    /// The rule.
    pub rule: Rule,
    /// The schedule.
    pub schedule: Schedule,
    /// Amplitude of the random controls (uniform in [−a, a] per component: symmetric).
    pub amplitude: f64,
    /// Duration a random control is applied; 0 = one smallest spacing (state units per unit control).
    pub babble_dt: f64,
    /// Seed.
    pub seed: u64,
}

impl Default for LearnConfig {
    fn default() -> Self {
        LearnConfig {
            rule: Rule::Regression,
            schedule: Schedule::RobbinsMonro { n0: 0.0 },
            amplitude: 1.0,
            babble_dt: 0.0,
            seed: 1,
        }
    }
}

/// Learned command connections and the statistics behind them.
#[derive(Debug, Clone)]
pub struct Learner {
    rule: Rule,
    schedule: Schedule,
    dim: usize,
    controls: usize,
    /// Running mean control (Gated), the command itself (Printed, Hebbian), per connection id.
    mean_control: Vec<f64>,
    /// Running mean observed velocity (Gated) or its Hebbian association (Hebbian), per
    /// connection id.
    mean_velocity: Vec<f64>,
    /// Accumulated gate (Gated, Regression, Printed) or samples taken part in (Hebbian), per
    /// connection id.
    mass: Vec<f64>,
    /// Regression moments per connection id: C_uv (m × n) then C_vv (n × n), row-major.
    moments: Vec<f64>,
    samples: u64,
    /// Prequential error of the commands on the movements seen since it was last taken: the
    /// sum of the angles (degrees) and their number.
    observed: (f64, u64),
}

impl Learner {
    /// A learner with all commands zero.
    pub fn new(
        disc: &dyn Discretization,
        controls: usize,
        rule: Rule,
        schedule: Schedule,
    ) -> Result<Self, ModelError> {
        match schedule {
            Schedule::Constant { alpha } if !(alpha > 0.0 && alpha < 1.0) => {
                return Err(ModelError::invalid(
                    "learning rate",
                    format!("{alpha} (must be in (0, 1))"),
                ))
            }
            Schedule::RobbinsMonro { n0 } if !(n0.is_finite() && n0 >= 0.0) => {
                return Err(ModelError::invalid("Robbins-Monro n0", format!("{n0}")))
            }
            _ => {}
        }
        if controls == 0 {
            return Err(ModelError::invalid("controls", "0"));
        }
        let ids = disc.connection_ids();
        Ok(Learner {
            rule,
            schedule,
            dim: disc.dim(),
            controls,
            mean_control: vec![0.0; ids * controls],
            mean_velocity: vec![0.0; ids * disc.dim()],
            mass: vec![0.0; ids],
            moments: if rule == Rule::Regression {
                vec![0.0; ids * Self::moment_len(disc.dim(), controls)]
            } else {
                vec![]
            },
            samples: 0,
            observed: (0.0, 0),
        })
    }

    /// Bytes a learner for `controls` on `disc` with `rule` allocates (its tables), computed
    /// without allocating: what the service reserves before it makes one.
    pub fn bytes_for(disc: &dyn Discretization, controls: usize, rule: Rule) -> u64 {
        let (ids, n, m) = (
            disc.connection_ids() as u64,
            disc.dim() as u64,
            controls as u64,
        );
        let moments = if rule == Rule::Regression {
            m * n + n * n
        } else {
            0
        };
        ids.saturating_mul(m + n + 1 + moments).saturating_mul(8)
    }

    fn moment_len(n: usize, m: usize) -> usize {
        m * n + n * n
    }

    /// Samples seen.
    pub fn samples(&self) -> u64 {
        self.samples
    }
    /// The rule.
    pub fn rule(&self) -> Rule {
        self.rule
    }
    /// The schedule.
    pub fn schedule(&self) -> Schedule {
        self.schedule
    }
    /// Accumulated gate per connection id (for [`Rule::Hebbian`], the samples each interneuron
    /// took part in).
    pub fn mass(&self) -> &[f64] {
        &self.mass
    }

    /// One Hebbian update from a movement: the interneurons read on the equilibrium between the
    /// coded states before and after, the control `u` that was applied and the observed velocity.
    pub fn observe(&mut self, inter: &InterneuronOutputs, u: &[f64], velocity: &[f64]) {
        self.samples += 1;
        let m = self.controls;
        let n = self.dim;
        match self.rule {
            Rule::Hebbian => {
                for unit in &inter.units {
                    let out = unit.weight * unit.flow;
                    if out == 0.0 || !out.is_finite() {
                        continue;
                    }
                    let id = unit.connection as usize;
                    self.mass[id] += 1.0;
                    let alpha = match self.schedule {
                        Schedule::Constant { alpha } => alpha,
                        Schedule::RobbinsMonro { n0 } => 1.0 / (n0 + self.mass[id]),
                    };
                    pull(&mut self.mean_control[id * m..(id + 1) * m], u, out, alpha);
                    pull(
                        &mut self.mean_velocity[id * n..(id + 1) * n],
                        velocity,
                        out,
                        alpha,
                    );
                }
            }
            Rule::Printed => {
                let alpha = match self.schedule {
                    Schedule::Constant { alpha } => alpha,
                    Schedule::RobbinsMonro { n0 } => 1.0 / (n0 + self.samples as f64),
                };
                // every command decays, the active ones are pulled towards s_i I_ij u
                for v in &mut self.mean_control {
                    *v *= 1.0 - alpha;
                }
                for unit in &inter.units {
                    let out = unit.weight * unit.flow;
                    let id = unit.connection as usize;
                    for k in 0..m {
                        self.mean_control[id * m + k] += alpha * out * u[k];
                    }
                    self.mass[id] += out.abs();
                }
            }
            Rule::Regression => {
                let len = Self::moment_len(n, m);
                for (id, a) in gates(inter) {
                    self.mass[id] += a;
                    let (keep, add) = match self.schedule {
                        Schedule::Constant { alpha } => (1.0 - alpha * a, alpha * a),
                        Schedule::RobbinsMonro { .. } => (1.0, a),
                    };
                    let mom = &mut self.moments[id * len..(id + 1) * len];
                    let (cuv, cvv) = mom.split_at_mut(m * n);
                    for r in 0..m {
                        for c in 0..n {
                            let x = &mut cuv[r * n + c];
                            *x = keep * *x + add * u[r] * velocity[c];
                        }
                    }
                    for r in 0..n {
                        for c in 0..n {
                            let x = &mut cvv[r * n + c];
                            *x = keep * *x + add * velocity[r] * velocity[c];
                        }
                    }
                }
            }
            Rule::Gated => {
                for (id, a) in gates(inter) {
                    self.mass[id] += a;
                    let eta = match self.schedule {
                        Schedule::Constant { alpha } => alpha * a,
                        Schedule::RobbinsMonro { n0 } => a / (n0 + self.mass[id]),
                    };
                    pull(&mut self.mean_control[id * m..(id + 1) * m], u, 1.0, eta);
                    pull(
                        &mut self.mean_velocity[id * n..(id + 1) * n],
                        velocity,
                        1.0,
                        eta,
                    );
                }
            }
        }
    }

    /// The learned command connections on `disc` (scale-normalised for [`Rule::Gated`] and
    /// [`Rule::Hebbian`]; a connection never trained, or whose mean movement does not go its way,
    /// gets zero).
    pub fn commands(&self, disc: &dyn Discretization) -> CommandTable {
        let m = self.controls;
        let mut t = CommandTable::zeros(disc.connection_ids(), m);
        if self.rule == Rule::Printed {
            t.values.copy_from_slice(&self.mean_control);
            return t;
        }
        self.for_each_trained(disc, &mut |id, g| {
            self.command_of(id, g, &mut t.values[id * m..(id + 1) * m]);
        });
        t
    }

    /// The learned command of connection `id` with geometry vector `g` into `out` (left as it
    /// is when the connection has none yet); false when it has none: never trained, its mean
    /// movement does not go its way, or its fit is not finite.
    fn command_of(&self, id: usize, g: &[f64], out: &mut [f64]) -> bool {
        let (n, m) = (self.dim, self.controls);
        if self.mass[id] <= 0.0 {
            return false;
        }
        match self.rule {
            Rule::Printed => {
                out.copy_from_slice(&self.mean_control[id * m..(id + 1) * m]);
                true
            }
            Rule::Regression => {
                let len = Self::moment_len(n, m);
                let mom = &self.moments[id * len..(id + 1) * len];
                let cuv = DMatrix::from_row_slice(m, n, &mom[..m * n]);
                let cvv = DMatrix::from_row_slice(n, n, &mom[m * n..]);
                let Some(inv) = truncated_inverse(cvv) else {
                    return false;
                };
                let u = cuv * inv * nalgebra::DVector::from_column_slice(g);
                if !u.iter().all(|x| x.is_finite()) {
                    return false;
                }
                out.copy_from_slice(u.as_slice());
                true
            }
            Rule::Hebbian | Rule::Gated => {
                let len = g.iter().map(|x| x * x).sum::<f64>().sqrt();
                let along: f64 = (0..n)
                    .map(|k| self.mean_velocity[id * n + k] * g[k] / len)
                    .sum();
                if along <= 1e-12 {
                    return false;
                }
                let scale = len / along;
                for k in 0..m {
                    out[k] = self.mean_control[id * m + k] * scale;
                }
                true
            }
        }
    }

    /// The control layer's output for the interneuron outputs `inter` with the commands learned
    /// so far, `û = Σ (s_i/s) I_ij u_ij` (Eq. 15–16), into `out`; false when every connection of
    /// `inter` is still untrained (then `out` is zero).
    pub fn predict(
        &self,
        disc: &dyn Discretization,
        inter: &InterneuronOutputs,
        out: &mut Vec<f64>,
    ) -> bool {
        let (n, m) = (self.dim, self.controls);
        out.clear();
        out.resize(m, 0.0);
        let (mut ci, mut cj, mut g) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let mut cmd = vec![0.0; m];
        let mut any = false;
        let mut from = usize::MAX;
        for unit in &inter.units {
            let coeff = unit.weight * unit.flow;
            if coeff == 0.0 || !coeff.is_finite() {
                continue;
            }
            if unit.from as usize != from {
                from = unit.from as usize;
                disc.centre(from, &mut ci);
            }
            disc.centre(unit.to as usize, &mut cj);
            for k in 0..n {
                g[k] = cj[k] - ci[k];
            }
            if self.command_of(unit.connection as usize, &g, &mut cmd) {
                any = true;
                for k in 0..m {
                    out[k] += coeff * cmd[k];
                }
            }
        }
        any
    }

    /// Records the prequential error of one sample before it is learned from: the angle between
    /// the control `u` that produced the movement and the control [`Learner::predict`] gives for
    /// its interneuron outputs (90° when its connections are all untrained).
    pub fn record_prediction(
        &mut self,
        disc: &dyn Discretization,
        inter: &InterneuronOutputs,
        u: &[f64],
    ) {
        let mut uhat = Vec::with_capacity(self.controls);
        let deg = if self.predict(disc, inter, &mut uhat) {
            angle_deg(u, &uhat)
        } else {
            90.0
        };
        self.observed.0 += deg;
        self.observed.1 += 1;
    }

    /// The mean prequential error (degrees) of the samples recorded since the last call, and
    /// resets it; `None` when none was recorded.
    pub fn take_observed_error_deg(&mut self) -> Option<f64> {
        let (sum, count) = std::mem::take(&mut self.observed);
        (count > 0).then(|| sum / count as f64)
    }

    /// Calls `f(id, g)` for every connection the learner has seen gated activity on, `g` the
    /// connection vector from its source's centre to its target's.
    fn for_each_trained(&self, disc: &dyn Discretization, f: &mut dyn FnMut(usize, &[f64])) {
        disc.for_each_connection_vector(&mut |id, g| {
            if self.mass[id] > 0.0 {
                f(id, g);
            }
        });
    }
}

impl Learner {
    /// The commands as the rule holds them, before any scale normalisation: the `u_ij` of
    /// [`Rule::Hebbian`] and [`Rule::Printed`], the mean controls of [`Rule::Gated`]; for
    /// [`Rule::Regression`], whose moments are not commands, the fitted commands.
    pub fn raw_commands(&self, disc: &dyn Discretization) -> CommandTable {
        if self.rule == Rule::Regression {
            return self.commands(disc);
        }
        CommandTable::from_values(
            disc.connection_ids(),
            self.controls,
            self.mean_control.clone(),
        )
        .expect("the learner's table has one command per connection id")
    }

    /// The learned connections where the learner has seen at least `min_mass` of gated activity,
    /// `base` elsewhere: online adaptation refines a controller's commands where the plant went
    /// and leaves the rest as they were (a fresh learner alone would zero every connection it has
    /// not seen yet).
    pub fn commands_over(
        &self,
        disc: &dyn Discretization,
        base: &dyn CommandConnections,
        min_mass: f64,
    ) -> CommandTable {
        let learned = self.commands(disc);
        let mut t = CommandTable::materialize(disc, base);
        for (id, &mass) in self.mass.iter().enumerate() {
            if mass >= min_mass {
                t.get_mut(id).copy_from_slice(learned.get(id));
            }
        }
        t
    }
}

/// The gated connections of a sample and their gates: each interneuron's rectified output
/// `(s_i/s)·max(I_ij, 0)` over the largest of them, where positive.
fn gates(inter: &InterneuronOutputs) -> impl Iterator<Item = (usize, f64)> + '_ {
    let top = top_gate(inter);
    inter.units.iter().filter_map(move |unit| {
        let a = unit.weight * unit.flow.max(0.0) / top?;
        (a > 0.0).then_some((unit.connection as usize, a))
    })
}

/// Moves each running mean `mean[k]` a step `rate` towards `scale · target[k]`.
fn pull(mean: &mut [f64], target: &[f64], scale: f64, rate: f64) {
    for (c, &x) in mean.iter_mut().zip(target) {
        *c += rate * (scale * x - *c);
    }
}

/// The largest rectified interneuron output `(s_i/s)·max(I_ij, 0)` of a sample, which normalises
/// the gates; `None` when no interneuron carries flow.
fn top_gate(inter: &InterneuronOutputs) -> Option<f64> {
    let top = inter
        .units
        .iter()
        .map(|x| x.weight * x.flow.max(0.0))
        .fold(0.0, f64::max);
    (top > 0.0).then_some(top)
}

/// Eigen-directions of a connection's movement moments `C_vv` below this fraction of the largest
/// are left out of its fit: directions in which its movements reached less than 1 % of their
/// extent along the best-explored one. A plant whose gain is a hundred times weaker in some
/// direction still has it fitted.
pub const MIN_EIGEN_FRACTION: f64 = 1e-4;

/// The pseudo-inverse of the symmetric moments `c` over the directions the movements explored
/// (eigenvalues at least [`MIN_EIGEN_FRACTION`] of the largest); `None` when there are none.
/// Inverting a direction seen in a sample or two amplifies their noise without bound: measured
/// on a physics plant, such connections had commands thousands of times too long, and one was
/// enough to throw the plant out of its box.
fn truncated_inverse(c: DMatrix<f64>) -> Option<DMatrix<f64>> {
    let n = c.nrows();
    let eig = c.symmetric_eigen();
    let top = eig.eigenvalues.iter().cloned().fold(0.0, f64::max);
    if !(top > 0.0 && top.is_finite()) {
        return None;
    }
    let mut inv = DMatrix::zeros(n, n);
    for (k, &l) in eig.eigenvalues.iter().enumerate() {
        if l >= MIN_EIGEN_FRACTION * top {
            let e = eig.eigenvectors.column(k);
            inv += e * e.transpose() / l;
        }
    }
    Some(inv)
}

/// The angle in degrees between two vectors; 90° when either is zero (no direction to agree with).
pub fn angle_deg(a: &[f64], b: &[f64]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let den = (a.iter().map(|x| x * x).sum::<f64>() * b.iter().map(|x| x * x).sum::<f64>()).sqrt();
    if !(den > 0.0 && den.is_finite()) {
        return 90.0;
    }
    (dot / den).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Accuracy of command connections against the plant: for every connection between active
/// neurons, the speed its command produces at `c_i`, `v_ij = g(c_i) + f(c_i) u_ij`, against the
/// geometry vector `g_ij` (Eq. 14).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct CommandError {
    /// Largest relative deviation `|v_ij − g_ij| / |g_ij|` (the paper's Fig. 8 "maximum deviation").
    pub max: f64,
    /// Mean relative deviation (Fig. 9's "average error").
    pub mean: f64,
    /// 90th percentile of the relative deviation.
    pub p90: f64,
    /// Mean angle between v_ij and g_ij, degrees.
    pub mean_angle_deg: f64,
    /// Median of `|v_ij| / |g_ij|`: the commands' length against Eq. 14's (1 = exact).
    pub median_scale: f64,
    /// Connections compared.
    pub connections: usize,
}

/// Compares `commands` with the plant's true inverse dynamics over the connections of `space`.
pub fn command_error(
    disc: &dyn Discretization,
    space: &FreeSpace,
    plant: &dyn Plant,
    commands: &dyn CommandConnections,
) -> CommandError {
    let n = disc.dim();
    let m = plant.controls();
    let mut f = DMatrix::zeros(n, m);
    let mut g0 = vec![0.0; n];
    let mut ci = vec![0.0; n];
    let mut cj = vec![0.0; n];
    let mut u = vec![0.0; m];
    let mut errs = Vec::new();
    let mut scales = Vec::new();
    let mut angle_sum = 0.0;
    for a in 0..space.len() {
        let i = space.neuron(a);
        disc.centre(i, &mut ci);
        plant.gain(&ci, &mut f);
        plant.drift(&ci, &mut g0);
        disc.for_each_connection(i, &mut |j, id| {
            if space.slot(j).is_none() {
                return;
            }
            disc.centre(j, &mut cj);
            commands.command(disc, i, j, id, &mut u);
            let mut e2 = 0.0;
            let mut g2 = 0.0;
            let (mut dot, mut v2) = (0.0, 0.0);
            for r in 0..n {
                let v = g0[r] + (0..m).map(|c| f[(r, c)] * u[c]).sum::<f64>();
                let g = cj[r] - ci[r];
                e2 += (v - g).powi(2);
                g2 += g * g;
                dot += v * g;
                v2 += v * v;
            }
            errs.push((e2 / g2).sqrt());
            scales.push((v2 / g2).sqrt());
            let cos = if v2 > 0.0 {
                dot / (v2 * g2).sqrt()
            } else {
                0.0
            };
            angle_sum += cos.clamp(-1.0, 1.0).acos().to_degrees();
        });
    }
    if errs.is_empty() {
        return CommandError::default();
    }
    let count = errs.len();
    let mean = errs.iter().sum::<f64>() / count as f64;
    errs.sort_by(f64::total_cmp);
    scales.sort_by(f64::total_cmp);
    CommandError {
        median_scale: scales[count / 2],
        max: errs[count - 1],
        mean,
        p90: errs[(count * 9 / 10).min(count - 1)],
        mean_angle_deg: angle_sum / count as f64,
        connections: count,
    }
}

/// Everything a babbling run needs besides the learner.
pub struct Babbler<'a> {
    /// The discretization.
    pub disc: &'a dyn Discretization,
    /// Its free space.
    pub space: &'a FreeSpace,
    /// Obstacles (samples inside them are rejected).
    pub obstacles: &'a Obstacles,
    /// Receptive fields.
    pub coder: CoarseCoder,
    /// The plant babbled against.
    pub plant: &'a dyn Plant,
    /// Relaxation.
    pub solver: &'a mut dyn Relaxation,
    /// Relaxation residual.
    pub relax: RelaxOptions,
}

/// Where babbling movements come from when not from the model plant (e.g. a plant process).
pub type MovementSource<'a, E> = dyn FnMut(&mut Rng) -> Result<Movement, E> + 'a;

/// One babbling sample's movement.
#[derive(Debug, Clone, PartialEq)]
pub struct Movement {
    /// State before.
    pub before: Vec<f64>,
    /// Control applied.
    pub control: Vec<f64>,
    /// State after.
    pub after: Vec<f64>,
    /// Time the control was applied.
    pub dt: f64,
}

impl<'a> Babbler<'a> {
    /// A babbler in `space` (without the points inside `obstacles`) with the default receptive
    /// fields and relaxation residual ([`Babbler::coding`] and [`Babbler::relaxing`] change them).
    pub fn new(
        disc: &'a dyn Discretization,
        space: &'a FreeSpace,
        obstacles: &'a Obstacles,
        plant: &'a dyn Plant,
        solver: &'a mut dyn Relaxation,
    ) -> Self {
        Babbler {
            disc,
            space,
            obstacles,
            coder: CoarseCoder::default(),
            plant,
            solver,
            relax: RelaxOptions::default(),
        }
    }

    /// The same babbler with other receptive fields.
    pub fn coding(self, coder: CoarseCoder) -> Self {
        Babbler { coder, ..self }
    }

    /// The same babbler relaxing to another residual.
    pub fn relaxing(self, relax: RelaxOptions) -> Self {
        Babbler { relax, ..self }
    }

    /// Draws a random movement of the model plant from a random free state. Fails (naming the
    /// amplitude) when [`MAX_DRAWS`] draws in a row all start in an obstacle or leave free space:
    /// an amplitude that moves the plant out of the box in one babbling step, or a world with
    /// (almost) no free space, cannot be babbled in.
    pub fn random_movement(
        &self,
        rng: &mut Rng,
        cfg: &LearnConfig,
    ) -> Result<Movement, ModelError> {
        let n = self.disc.dim();
        let m = self.plant.controls();
        let dt = babble_dt(self.disc, cfg);
        let (lo, up) = (self.disc.lower(), self.disc.upper());
        let mut after = vec![0.0; n];
        for _ in 0..MAX_DRAWS {
            let before: Vec<f64> = (0..n).map(|a| rng.range(lo[a], up[a])).collect();
            let control: Vec<f64> = (0..m)
                .map(|_| rng.range(-cfg.amplitude, cfg.amplitude))
                .collect();
            if self.obstacles.contains(&before) {
                continue;
            }
            rk4_step(self.plant, &before, &control, dt, &mut after);
            if self.disc.check_point("after", &after).is_err() || self.obstacles.contains(&after) {
                continue;
            }
            return Ok(Movement {
                before,
                control,
                after: after.clone(),
                dt,
            });
        }
        Err(ModelError::invalid(
            "amplitude",
            format!(
                "{}: none of {MAX_DRAWS} random movements of the plant stayed in free space \
                 (lower the amplitude)",
                cfg.amplitude
            ),
        ))
    }

    /// Learns from one observed movement (which may come from a real plant). Returns false when the
    /// movement could not be used (e.g. it crossed into another component).
    pub fn learn_from(
        &mut self,
        learner: &mut Learner,
        mv: &Movement,
        flow: &mut ExternalFlow,
        sigma: &mut Vec<f64>,
        inter: &mut InterneuronOutputs,
    ) -> Result<bool, ModelError> {
        // a movement from a real plant is evidence only with a clock that advanced and finite
        // states: a frozen or NaN time would make the velocity infinite and poison the weights
        if !(mv.dt.is_finite() && mv.dt > 0.0)
            || mv.control.len() != learner.controls
            || !mv
                .before
                .iter()
                .chain(&mv.after)
                .chain(&mv.control)
                .all(|x| x.is_finite())
        {
            return Ok(false);
        }
        match flow.update(
            self.disc,
            self.space,
            &self.coder,
            &mv.before,
            Some(&mv.after),
        ) {
            Ok(()) => {}
            // a real plant may leave free space while babbling: not a sample, not an error
            Err(
                ModelError::NoPath { .. }
                | ModelError::InObstacle { .. }
                | ModelError::OutsideBox { .. },
            ) => return Ok(false),
            Err(e) => return Err(e),
        }
        sigma.clear();
        equilibrium(self.solver, self.space, flow, sigma, &self.relax)?;
        inter.compute(
            self.disc,
            self.space,
            sigma,
            &flow.start,
            Rectification::Signed,
        );
        let velocity: Vec<f64> = mv
            .after
            .iter()
            .zip(&mv.before)
            .map(|(a, b)| (a - b) / mv.dt)
            .collect();
        // prequential: the commands as they were before this sample predict its control
        learner.record_prediction(self.disc, inter, &mv.control);
        learner.observe(inter, &mv.control, &velocity);
        Ok(true)
    }

    /// Learns from `samples` usable movements drawn from `source` (e.g. a real plant process);
    /// fails when [`MAX_DRAWS`] movements in a row could not be used. Returns the samples learned
    /// from: fewer than asked when `stop` said so (it is asked before every sample).
    pub fn babble_from<E: From<ModelError>>(
        &mut self,
        learner: &mut Learner,
        samples: usize,
        rng: &mut Rng,
        source: &mut MovementSource<'_, E>,
        stop: &dyn Fn() -> bool,
    ) -> Result<usize, E> {
        let mut flow = ExternalFlow::default();
        let mut sigma = Vec::new();
        let mut inter = InterneuronOutputs::default();
        let (mut done, mut unused) = (0, 0);
        while done < samples {
            if stop() {
                break;
            }
            let mv = source(rng)?;
            if self.learn_from(learner, &mv, &mut flow, &mut sigma, &mut inter)? {
                done += 1;
                unused = 0;
            } else {
                unused += 1;
                if unused >= MAX_DRAWS {
                    return Err(ModelError::invalid(
                        "babbling",
                        format!(
                            "{unused} movements in a row could not be learned from (they left \
                             free space, or the plant's clock did not advance): check the \
                             amplitude and the plant"
                        ),
                    )
                    .into());
                }
            }
        }
        Ok(done)
    }

    /// Babbles `samples` times against the model plant, calling `progress(done)` every so often
    /// and asking `stop` before every sample; returns the samples learned from.
    pub fn babble(
        &mut self,
        learner: &mut Learner,
        samples: usize,
        cfg: &LearnConfig,
        rng: &mut Rng,
        progress: &mut dyn FnMut(usize),
        stop: &dyn Fn() -> bool,
    ) -> Result<usize, ModelError> {
        let mut flow = ExternalFlow::default();
        let mut sigma = Vec::new();
        let mut inter = InterneuronOutputs::default();
        let mut done = 0;
        while done < samples {
            if stop() {
                break;
            }
            let mv = self.random_movement(rng, cfg)?;
            if self.learn_from(learner, &mv, &mut flow, &mut sigma, &mut inter)? {
                done += 1;
                if done % 256 == 0 || done == samples {
                    progress(done);
                }
            }
        }
        Ok(done)
    }
}

/// Most draws in a row one babbling sample may take (movements that leave free space, or that
/// a plant's clock makes unusable) before the run fails.
pub const MAX_DRAWS: usize = 10_000;

/// How long a babbling control is applied: `cfg.babble_dt`, or one smallest spacing.
pub fn babble_dt(disc: &dyn Discretization, cfg: &LearnConfig) -> f64 {
    if cfg.babble_dt > 0.0 {
        cfg.babble_dt
    } else {
        disc.spacing().iter().cloned().fold(f64::INFINITY, f64::min)
    }
}

/// Parses a schedule name: `constant` (with `alpha`) or `robbins-monro` (with `n0`).
pub fn parse_schedule(name: &str, alpha: f64, n0: f64) -> Result<Schedule, ModelError> {
    match name {
        "constant" => Ok(Schedule::Constant { alpha }),
        "robbins-monro" | "robbins_monro" => Ok(Schedule::RobbinsMonro { n0 }),
        other => Err(ModelError::invalid(
            "schedule",
            format!("{other:?} (constant or robbins-monro)"),
        )),
    }
}

/// Parses a rule name: `hebbian`, `regression`, `gated` or `printed`.
pub fn parse_rule(name: &str) -> Result<Rule, ModelError> {
    match name {
        "hebbian" => Ok(Rule::Hebbian),
        "regression" => Ok(Rule::Regression),
        "gated" => Ok(Rule::Gated),
        "printed" => Ok(Rule::Printed),
        other => Err(ModelError::invalid(
            "rule",
            format!("{other:?} (hebbian, regression, gated or printed)"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Lattice;
    use crate::model::interneuron::Interneuron;
    use crate::model::plant::LinearPlant;
    use crate::model::rng::Rng;

    /// A 3×3 lattice over [0, 3]² (spacing 1, neuron (x, y) at x + 3y).
    fn lattice() -> Lattice {
        Lattice::new(&[0.0, 0.0], &[3.0, 3.0], &[3, 3], false).unwrap()
    }

    /// The Robbins–Monro schedule from the first sample on.
    const RM0: Schedule = Schedule::RobbinsMonro { n0: 0.0 };

    /// A learner on `l` (the tests' settings are always valid).
    fn new_learner(l: &Lattice, controls: usize, rule: Rule, schedule: Schedule) -> Learner {
        Learner::new(l, controls, rule, schedule).unwrap()
    }

    /// Asserts `got` equals `want` component by component within `tol`.
    fn assert_near(got: &[f64], want: &[f64], tol: f64) {
        assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < tol, "{got:?} vs {want:?}");
        }
    }

    /// The id of connection i → j on `l`.
    fn id_of(l: &Lattice, i: usize, j: usize) -> usize {
        let mut found = None;
        l.for_each_connection(i, &mut |k, id| {
            if k == j {
                found = Some(id);
            }
        });
        found.expect("neighbours")
    }

    /// Interneuron outputs with the given (from, to, weight, flow).
    fn outputs(l: &Lattice, units: &[(usize, usize, f64, f64)]) -> InterneuronOutputs {
        InterneuronOutputs {
            units: units
                .iter()
                .map(|&(i, j, weight, flow)| Interneuron {
                    from: i as u32,
                    to: j as u32,
                    connection: id_of(l, i, j) as u32,
                    flow,
                    weight,
                })
                .collect(),
            ..InterneuronOutputs::default()
        }
    }

    fn hebbian(l: &Lattice, schedule: Schedule) -> Learner {
        Learner::new(l, 2, Rule::Hebbian, schedule).unwrap()
    }

    #[test]
    fn hebbian_robbins_monro_is_the_average_of_the_samples_an_interneuron_took_part_in() {
        let l = lattice();
        let mut learner = hebbian(&l, RM0);
        let (a, b) = (id_of(&l, 4, 5), id_of(&l, 4, 7));
        // sample 1: both take part; sample 2: only 4 → 5; sample 3: 4 → 7 silent (zero flow)
        let samples = [
            (
                outputs(&l, &[(4, 5, 0.5, 2.0), (4, 7, 0.5, -1.0)]),
                [1.0, 2.0],
            ),
            (outputs(&l, &[(4, 5, 0.25, 4.0)]), [3.0, -1.0]),
            (
                outputs(&l, &[(4, 5, 1.0, 1.0), (4, 7, 1.0, 0.0)]),
                [-2.0, 0.5],
            ),
        ];
        for (inter, u) in &samples {
            learner.observe(inter, u, &[1.0, 0.0]);
        }
        let raw = learner.raw_commands(&l);
        // 4 → 5: outputs 1, 1, 1 with controls (1,2), (3,−1), (−2,0.5): mean (2/3, 1.5/3)
        let ua = raw.get(a);
        assert_near(ua, &[2.0 / 3.0, 0.5], 1e-12);
        // 4 → 7: one sample, output −0.5, control (1, 2); the silent one does not count
        let ub = raw.get(b);
        assert_near(ub, &[-0.5, -1.0], 1e-12);
        assert_eq!(learner.mass()[a], 3.0);
        assert_eq!(learner.mass()[b], 1.0);
        // an interneuron that never took part keeps a zero command
        assert!(raw.get(id_of(&l, 4, 3)).iter().all(|&x| x == 0.0));
    }

    #[test]
    fn hebbian_constant_rate_moves_a_fraction_alpha_towards_the_sample() {
        let l = lattice();
        let mut learner = hebbian(&l, Schedule::Constant { alpha: 0.25 });
        let id = id_of(&l, 4, 5);
        let inter = outputs(&l, &[(4, 5, 1.0, 2.0)]);
        learner.observe(&inter, &[1.0, -1.0], &[0.0, 0.0]);
        assert_eq!(learner.raw_commands(&l).get(id), &[0.5, -0.5]);
        learner.observe(&inter, &[1.0, -1.0], &[0.0, 0.0]);
        // 0.5 + 0.25 (2 − 0.5)
        assert_eq!(learner.raw_commands(&l).get(id), &[0.875, -0.875]);
    }

    #[test]
    fn hebbian_commands_move_the_plant_by_g_ij_along_the_connection() {
        let l = lattice();
        let mut learner = hebbian(&l, RM0);
        let id = id_of(&l, 4, 5); // g = (1, 0)
                                  // the control (2, 1) moved the plant at (0.5, 0.3): used at the length that makes the
                                  // associated movement's component along g equal to |g|, i.e. times 1 / 0.5
        let inter = outputs(&l, &[(4, 5, 1.0, 0.1)]);
        learner.observe(&inter, &[2.0, 1.0], &[0.5, 0.3]);
        let c = learner.commands(&l);
        let u = c.get(id);
        assert_near(u, &[4.0, 2.0], 1e-12);
        // a movement against the connection gives no command (not a reversed one)
        let mut back = hebbian(&l, RM0);
        back.observe(&inter, &[2.0, 1.0], &[-0.5, 0.3]);
        assert!(back.commands(&l).get(id).iter().all(|&x| x == 0.0));
    }

    #[test]
    fn the_printed_rule_decays_every_command_with_one_global_rate() {
        let l = lattice();
        let mut learner = new_learner(&l, 2, Rule::Printed, Schedule::Constant { alpha: 0.5 });
        let (a, b) = (id_of(&l, 4, 5), id_of(&l, 4, 7));
        learner.observe(&outputs(&l, &[(4, 5, 1.0, 1.0)]), &[2.0, 0.0], &[0.0, 0.0]);
        assert_eq!(learner.raw_commands(&l).get(a), &[1.0, 0.0]);
        // a sample in which 4 → 5 is silent still halves it
        learner.observe(&outputs(&l, &[(4, 7, 1.0, 1.0)]), &[0.0, 2.0], &[0.0, 0.0]);
        assert_eq!(learner.raw_commands(&l).get(a), &[0.5, 0.0]);
        assert_eq!(learner.raw_commands(&l).get(b), &[0.0, 1.0]);
    }

    #[test]
    fn regression_recovers_the_inverse_of_a_linear_plant_from_its_movements() {
        let l = lattice();
        let mut learner = new_learner(&l, 2, Rule::Regression, RM0);
        // plant v = F u with F = [[2, 0], [1, 1]]: the command for g = (1, 0) is F⁻¹ g = (0.5, −0.5)
        let f = |u: [f64; 2]| [2.0 * u[0], u[0] + u[1]];
        let inter = outputs(&l, &[(4, 5, 1.0, 1.0)]);
        for u in [[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [-1.0, 2.0]] {
            learner.observe(&inter, &u, &f(u));
        }
        let c = learner.commands(&l);
        let u = c.get(id_of(&l, 4, 5));
        assert_near(u, &[0.5, -0.5], 1e-6);
    }

    #[test]
    fn gated_average_ignores_negative_flows_and_normalises_the_length() {
        let l = lattice();
        let mut learner = new_learner(&l, 2, Rule::Gated, RM0);
        let id = id_of(&l, 4, 5);
        learner.observe(&outputs(&l, &[(4, 5, 1.0, 1.0)]), &[1.0, 1.0], &[0.5, 0.0]);
        // a negative flow does not gate 4 → 5
        learner.observe(&outputs(&l, &[(4, 5, 1.0, -1.0)]), &[9.0, 9.0], &[9.0, 0.0]);
        let u = learner.commands(&l).get(id).to_vec();
        assert_near(&u, &[2.0, 2.0], 1e-12);
        assert_eq!(learner.mass()[id], 1.0);
    }

    #[test]
    fn bad_rates_and_empty_controls_are_refused() {
        let l = lattice();
        for alpha in [0.0, 1.0, -0.1, f64::NAN] {
            assert!(Learner::new(&l, 2, Rule::Hebbian, Schedule::Constant { alpha }).is_err());
        }
        assert!(Learner::new(&l, 2, Rule::Hebbian, Schedule::RobbinsMonro { n0: -1.0 }).is_err());
        assert!(Learner::new(&l, 0, Rule::Hebbian, RM0).is_err());
        assert_eq!(parse_rule("hebbian").unwrap(), Rule::Hebbian);
        assert!(parse_rule("hebb")
            .unwrap_err()
            .to_string()
            .contains("hebbian"));
    }

    #[test]
    fn command_error_is_zero_for_the_exact_inverse_and_measures_scale_and_angle() {
        // spacings 0.5 and 2: the measures are relative to each connection's length
        let l = Lattice::new(&[0.0, 0.0], &[1.5, 6.0], &[3, 3], false).unwrap();
        let space = FreeSpace::all(&l).unwrap();
        let plant = LinearPlant::new(DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 1.0])).unwrap();
        let mut exact = CommandTable::zeros(l.connection_ids(), 2);
        let mut half_rotated = CommandTable::zeros(l.connection_ids(), 2);
        l.for_each_connection_vector(&mut |id, g| {
            exact.get_mut(id).copy_from_slice(&[g[0] / 2.0, g[1]]);
            // half the length, rotated by 90°: v = (−g_y, g_x) / 2
            half_rotated
                .get_mut(id)
                .copy_from_slice(&[-g[1] / 4.0, g[0] / 2.0]);
        });
        let e = command_error(&l, &space, &plant, &exact);
        assert!(e.max < 1e-12 && e.mean_angle_deg < 1e-6, "{e:?}");
        assert!((e.median_scale - 1.0).abs() < 1e-12);
        assert_eq!(e.connections, 24);
        let r = command_error(&l, &space, &plant, &half_rotated);
        assert!((r.mean_angle_deg - 90.0).abs() < 1e-9, "{r:?}");
        assert!((r.median_scale - 0.5).abs() < 1e-12);
        // |v − g| / |g| = |(−g_y/2 − g_x, g_x/2 − g_y)| / |g| = √1.25
        assert!((r.mean - 1.25f64.sqrt()).abs() < 1e-12, "{r:?}");
        // no command at all: no speed, 90° by convention, the whole length wrong
        let none = CommandTable::zeros(l.connection_ids(), 2);
        let z = command_error(&l, &space, &plant, &none);
        assert!((z.mean_angle_deg - 90.0).abs() < 1e-12, "{z:?}");
        assert!(
            z.median_scale == 0.0 && (z.mean - 1.0).abs() < 1e-12 && (z.max - 1.0).abs() < 1e-12
        );
    }

    fn unit_square(k: usize) -> (Lattice, FreeSpace) {
        let l = Lattice::unit(2, k).unwrap();
        let space = FreeSpace::all(&l).unwrap();
        (l, space)
    }

    /// What a babbler borrows: the unit square of k² neurons, its obstacles, a plant, a solver.
    struct Rig<P> {
        l: Lattice,
        space: FreeSpace,
        obstacles: Obstacles,
        plant: P,
        solver: crate::model::relax::ConjugateGradient,
    }

    /// The rig of `k²` neurons on the unit square without obstacles.
    fn rig<P: Plant>(k: usize, plant: P) -> Rig<P> {
        let (l, space) = unit_square(k);
        let obstacles = Obstacles::none(&l);
        let solver = crate::model::relax::ConjugateGradient::default();
        Rig {
            l,
            space,
            obstacles,
            plant,
            solver,
        }
    }

    impl<P: Plant> Rig<P> {
        fn babbler(&mut self) -> Babbler<'_> {
            Babbler::new(
                &self.l,
                &self.space,
                &self.obstacles,
                &self.plant,
                &mut self.solver,
            )
            .relaxing(RelaxOptions {
                tolerance: 1e-8,
                max_iterations: 10_000,
                max_work: 0,
            })
        }
    }

    #[test]
    fn random_movements_stay_in_free_space_and_move_by_the_plant() {
        let mut rig = rig(8, LinearPlant::paper());
        rig.obstacles = Obstacles::new(
            &[0.0, 0.0],
            &[1.0, 1.0],
            vec![crate::model::obstacles::Obstacle::ball(&[0.5, 0.5], 0.3)],
        )
        .unwrap();
        let l = rig.l.clone();
        let b = rig.babbler();
        let cfg = LearnConfig {
            amplitude: 0.5,
            ..LearnConfig::default()
        };
        assert_eq!(babble_dt(&l, &cfg), 0.125);
        assert_eq!(
            babble_dt(
                &l,
                &LearnConfig {
                    babble_dt: 0.3,
                    ..cfg
                }
            ),
            0.3
        );
        let mut rng = Rng::new(4);
        for _ in 0..200 {
            let mv = b.random_movement(&mut rng, &cfg).unwrap();
            assert!(!b.obstacles.contains(&mv.before) && !b.obstacles.contains(&mv.after));
            assert!(mv.control.iter().all(|u| u.abs() <= 0.5));
            // f0 is linear: after = before + dt f0 u exactly
            let v = [mv.control[0] - mv.control[2], mv.control[1] - mv.control[3]];
            for k in 0..2 {
                assert!((mv.after[k] - mv.before[k] - mv.dt * v[k]).abs() < 1e-12);
                assert!((0.0..=1.0).contains(&mv.after[k]));
            }
        }
        // an amplitude that leaves the box in one step cannot be babbled with
        let huge = LearnConfig {
            amplitude: 1e9,
            ..cfg
        };
        let e = b.random_movement(&mut rng, &huge).unwrap_err().to_string();
        assert!(e.contains("amplitude"), "{e}");
    }

    #[test]
    fn learning_from_a_movement_refuses_broken_clocks_and_counts_samples() {
        let mut rig = rig(8, LinearPlant::paper());
        let l = rig.l.clone();
        let mut b = rig.babbler();
        let mut learner = new_learner(&l, 4, Rule::Hebbian, RM0);
        let (mut flow, mut sigma, mut inter) = (
            ExternalFlow::default(),
            Vec::new(),
            InterneuronOutputs::default(),
        );
        let good = Movement {
            before: vec![0.5, 0.5],
            control: vec![1.0, 0.0, 0.0, 0.0],
            after: vec![0.625, 0.5],
            dt: 0.125,
        };
        let bad = [
            Movement {
                dt: 0.0,
                ..good.clone()
            },
            Movement {
                dt: f64::NAN,
                ..good.clone()
            },
            Movement {
                dt: -1.0,
                ..good.clone()
            },
            Movement {
                after: vec![f64::NAN, 0.5],
                ..good.clone()
            },
            Movement {
                control: vec![1.0, 0.0],
                ..good.clone()
            },
            Movement {
                control: vec![f64::INFINITY, 0.0, 0.0, 0.0],
                ..good.clone()
            },
            Movement {
                after: vec![1.5, 0.5],
                ..good.clone()
            },
        ];
        for mv in &bad {
            assert!(!b
                .learn_from(&mut learner, mv, &mut flow, &mut sigma, &mut inter)
                .unwrap());
        }
        assert_eq!(learner.samples(), 0);
        assert!(b
            .learn_from(&mut learner, &good, &mut flow, &mut sigma, &mut inter)
            .unwrap());
        assert_eq!(learner.samples(), 1);
        // the movement went east: the east connections of the start's neurons learned a command
        // that moves the plant east
        let c = learner.commands(&l);
        let e = command_error(&l, b.space, b.plant, &c);
        assert!(e.connections > 0);
        let mut east = 0;
        for i in 0..l.len() {
            l.for_each_connection(i, &mut |j, id| {
                let u = c.get(id);
                if j == i + 1 && u.iter().any(|&x| x != 0.0) {
                    assert!(u[0] - u[2] > 0.0, "{u:?}");
                    east += 1;
                }
            });
        }
        assert!(east > 0);
    }

    #[test]
    fn babbling_stops_when_asked_and_reports_progress() {
        let mut rig = rig(6, LinearPlant::paper());
        let l = rig.l.clone();
        let mut b = rig.babbler();
        let cfg = LearnConfig::default();
        let mut learner = new_learner(&l, 4, cfg.rule, cfg.schedule);
        let asked = std::cell::Cell::new(0);
        let stop = || {
            asked.set(asked.get() + 1);
            asked.get() > 300
        };
        let mut reports = vec![];
        let done = b
            .babble(
                &mut learner,
                1000,
                &cfg,
                &mut Rng::new(2),
                &mut |k| reports.push(k),
                &stop,
            )
            .unwrap();
        assert_eq!(done, 300);
        assert_eq!(learner.samples(), 300);
        assert_eq!(reports, vec![256]);
        // to the end: the last sample is reported
        let mut all = new_learner(&l, 4, cfg.rule, cfg.schedule);
        let mut reports = vec![];
        b.babble(
            &mut all,
            300,
            &cfg,
            &mut Rng::new(2),
            &mut |k| reports.push(k),
            &|| false,
        )
        .unwrap();
        assert_eq!(reports, vec![256, 300]);
        // the same seed, the same samples: the stopped run learned what the full one did
        assert_eq!(all.commands(&l), learner.commands(&l));
        // a source whose movements are never usable fails after MAX_DRAWS of them
        let mut broken = new_learner(&l, 4, cfg.rule, cfg.schedule);
        let mut source = |_: &mut Rng| -> Result<Movement, ModelError> {
            Ok(Movement {
                before: vec![0.5, 0.5],
                control: vec![0.0; 4],
                after: vec![0.5, 0.5],
                dt: 0.0,
            })
        };
        let e = b
            .babble_from(&mut broken, 5, &mut Rng::new(1), &mut source, &|| false)
            .unwrap_err();
        assert!(e.to_string().contains("babbling"), "{e}");
    }

    #[test]
    fn adaptation_keeps_the_base_commands_where_the_learner_saw_too_little() {
        let l = lattice();
        let mut learner = hebbian(&l, RM0);
        let id = id_of(&l, 4, 5);
        learner.observe(&outputs(&l, &[(4, 5, 1.0, 1.0)]), &[2.0, 0.0], &[1.0, 0.0]);
        let mut base = CommandTable::zeros(l.connection_ids(), 2);
        for v in base.values.iter_mut() {
            *v = 7.0;
        }
        let t = learner.commands_over(&l, &base, 1.0);
        assert_eq!(t.get(id), &[2.0, 0.0]);
        assert_eq!(t.get(id_of(&l, 4, 7)), &[7.0, 7.0]);
        let t = learner.commands_over(&l, &base, 2.0);
        assert_eq!(t.get(id), &[7.0, 7.0]);
        // what a learner allocates, computed without allocating (3-D, 5 controls: no two of
        // n·m, n + m, n·n, n + n coincide)
        let cube = Lattice::new(&[0.0; 3], &[1.0; 3], &[3, 3, 3], false).unwrap();
        let ids = cube.connection_ids() as u64;
        for rule in [Rule::Hebbian, Rule::Printed, Rule::Gated, Rule::Regression] {
            let made = Learner::new(&cube, 5, rule, RM0).unwrap();
            let held = made.mean_control.len()
                + made.mean_velocity.len()
                + made.mass.len()
                + made.moments.len();
            assert_eq!(
                Learner::bytes_for(&cube, 5, rule),
                8 * held as u64,
                "{rule:?}"
            );
        }
        assert_eq!(
            Learner::bytes_for(&cube, 5, Rule::Regression),
            ids * (5 + 3 + 1 + 15 + 9) * 8
        );
        assert_eq!(Learner::bytes_for(&cube, 5, Rule::Hebbian), ids * 9 * 8);
        assert_eq!(
            parse_schedule("constant", 0.1, 0.0).unwrap(),
            Schedule::Constant { alpha: 0.1 }
        );
        assert_eq!(
            parse_schedule("robbins-monro", 0.1, 2.0).unwrap(),
            Schedule::RobbinsMonro { n0: 2.0 }
        );
        assert!(parse_schedule("adam", 0.1, 0.0).is_err());
        assert_eq!(learner.rule(), Rule::Hebbian);
        assert_eq!(learner.schedule(), RM0);
    }

    #[test]
    fn hebbian_lengths_come_from_the_average_of_the_associated_movements() {
        let l = lattice();
        let mut learner = hebbian(&l, Schedule::RobbinsMonro { n0: 1.0 });
        let id = id_of(&l, 4, 5); // g = (1, 0)
                                  // outputs 1 and 2, controls (1, 0) and (0, 1), movements (0.5, 0) and (0.25, 0.5);
                                  // with n0 = 1: u = (1·(1,0)/2 after one, then + (2·(0,1) − u)/3)
        learner.observe(&outputs(&l, &[(4, 5, 1.0, 1.0)]), &[1.0, 0.0], &[0.5, 0.0]);
        learner.observe(&outputs(&l, &[(4, 5, 0.5, 4.0)]), &[0.0, 1.0], &[0.25, 0.5]);
        let u = [0.5 + (0.0 - 0.5) / 3.0, (2.0 - 0.0) / 3.0];
        let v = [0.25 + (0.5 - 0.25) / 3.0, (1.0 - 0.0) / 3.0];
        let raw = learner.raw_commands(&l);
        assert!((raw.get(id)[0] - u[0]).abs() < 1e-12 && (raw.get(id)[1] - u[1]).abs() < 1e-12);
        let c = learner.commands(&l);
        for k in 0..2 {
            assert!(
                (c.get(id)[k] - u[k] / v[0]).abs() < 1e-12,
                "{:?}",
                c.get(id)
            );
        }
    }

    #[test]
    fn the_printed_rule_under_robbins_monro_uses_the_global_sample_count() {
        let l = lattice();
        let mut learner = new_learner(&l, 1, Rule::Printed, Schedule::RobbinsMonro { n0: 1.0 });
        let id = id_of(&l, 4, 5);
        // output 0.5 · 4 = 2 with u = 1: α = 1/2 then 1/3
        learner.observe(&outputs(&l, &[(4, 5, 0.5, 4.0)]), &[1.0], &[0.0, 0.0]);
        assert!((learner.raw_commands(&l).get(id)[0] - 1.0).abs() < 1e-12);
        learner.observe(&outputs(&l, &[(4, 5, 0.5, -4.0)]), &[1.0], &[0.0, 0.0]);
        // (1 − 1/3) · 1 + (1/3) · (−2)
        assert!((learner.raw_commands(&l).get(id)[0] - 0.0).abs() < 1e-12);
        assert_eq!(learner.mass()[id], 4.0);
    }

    #[test]
    fn regression_moments_are_gated_and_forget_at_a_constant_rate() {
        let l = lattice();
        let mut learner = new_learner(&l, 1, Rule::Regression, Schedule::Constant { alpha: 0.5 });
        let (a, b) = (id_of(&l, 4, 5), id_of(&l, 4, 7));
        // outputs 2 (the top) and 0.5: gates 1 and 0.25
        let inter = outputs(&l, &[(4, 5, 0.5, 4.0), (4, 7, 0.5, 1.0)]);
        learner.observe(&inter, &[1.0], &[2.0, 1.0]);
        learner.observe(&inter, &[3.0], &[1.0, -1.0]);
        let len = Learner::moment_len(2, 1);
        // for b: keep 1 − 0.5·0.25 = 0.875, add 0.125
        let mom = &learner.moments[b * len..(b + 1) * len];
        let want_cuv = [
            0.875 * 0.125 * 2.0 + 0.125 * 3.0,
            0.875 * 0.125 + 0.125 * -3.0,
        ];
        let want_cvv = [
            0.875 * 0.125 * 4.0 + 0.125,
            0.875 * 0.125 * 2.0 - 0.125,
            0.875 * 0.125 * 2.0 - 0.125,
            0.875 * 0.125 + 0.125,
        ];
        for (got, want) in mom.iter().zip(want_cuv.iter().chain(&want_cvv)) {
            assert!((got - want).abs() < 1e-12, "{mom:?}");
        }
        assert!((learner.mass()[b] - 0.5).abs() < 1e-12);
        assert!((learner.mass()[a] - 2.0).abs() < 1e-12);
        // for a: keep 0.5, add 0.5
        let mom = &learner.moments[a * len..(a + 1) * len];
        assert!((mom[0] - (0.25 * 2.0 + 0.5 * 3.0)).abs() < 1e-12, "{mom:?}");
    }

    #[test]
    fn gated_rates_follow_the_gate_under_both_schedules() {
        let l = lattice();
        let (a, b) = (id_of(&l, 4, 5), id_of(&l, 4, 7));
        // outputs 2 (the top) and 0.5: gates 1 and 0.25
        let inter = outputs(&l, &[(4, 5, 0.5, 4.0), (4, 7, 0.5, 1.0)]);
        let samples = [([2.0], [1.0, 0.5]), ([4.0], [3.0, 1.5])];
        // constant α = 0.5: steps α·gate = 0.5 and 0.125
        let mut constant = new_learner(&l, 1, Rule::Gated, Schedule::Constant { alpha: 0.5 });
        // Robbins–Monro, n0 = 1: steps gate / (1 + mass so far, this sample included)
        let mut rm = new_learner(&l, 1, Rule::Gated, Schedule::RobbinsMonro { n0: 1.0 });
        for (u, v) in &samples {
            constant.observe(&inter, u, v);
            rm.observe(&inter, u, v);
        }
        let step = |x: f64, eta: f64, s: f64| x + eta * (s - x);
        let cases = [
            (&constant, a, [0.5, 0.5]),
            (&constant, b, [0.125, 0.125]),
            (&rm, a, [1.0 / 2.0, 1.0 / 3.0]),
            (&rm, b, [0.25 / 1.25, 0.25 / 1.5]),
        ];
        for (learner, id, eta) in cases {
            let want_u = step(step(0.0, eta[0], 2.0), eta[1], 4.0);
            let want_v = [
                step(step(0.0, eta[0], 1.0), eta[1], 3.0),
                step(step(0.0, eta[0], 0.5), eta[1], 1.5),
            ];
            let raw = learner.raw_commands(&l);
            assert!((raw.get(id)[0] - want_u).abs() < 1e-12, "{:?}", raw.get(id));
            // 4 → 5 runs along x, 4 → 7 along y: the command is scaled by |g| / (v · ĝ), |g| = 1
            let along = if id == a { want_v[0] } else { want_v[1] };
            let c = learner.commands(&l);
            assert!(
                (c.get(id)[0] - want_u / along).abs() < 1e-12,
                "{:?} vs {}",
                c.get(id),
                want_u / along
            );
        }
        assert!((constant.mass()[b] - 0.5).abs() < 1e-12);
    }

    #[test]
    fn command_lengths_follow_the_connection_length_on_an_uneven_lattice() {
        // spacing 0.5 along x, 2 along y
        let l = Lattice::new(&[0.0, 0.0], &[1.5, 6.0], &[3, 3], false).unwrap();
        let (x, y) = (id_of(&l, 4, 5), id_of(&l, 4, 7));
        for rule in [Rule::Hebbian, Rule::Gated] {
            let mut learner = new_learner(&l, 2, rule, RM0);
            // one sample each; the movement (0.25, 0.1) resp. (0.1, 0.5) per control (2, 1)
            learner.observe(&outputs(&l, &[(4, 5, 1.0, 1.0)]), &[2.0, 1.0], &[0.25, 0.1]);
            learner.observe(&outputs(&l, &[(4, 7, 1.0, 1.0)]), &[2.0, 1.0], &[0.1, 0.5]);
            let c = learner.commands(&l);
            // used at |g| / (v · ĝ): 0.5 / 0.25 = 2 along x, 2 / 0.5 = 4 along y
            for (id, scale) in [(x, 2.0), (y, 4.0)] {
                let u = c.get(id);
                assert_near(u, &[2.0 * scale, scale], 1e-12);
            }
        }
    }

    #[test]
    fn a_connection_seen_moving_one_way_gets_the_least_squares_command_in_that_direction() {
        // one movement (0.01, 0) under the control 1: the moments are singular; over the one
        // direction explored the fit is exact, 0.01 / 1e-4 along g = (1, 0)
        let l = lattice();
        let mut learner = new_learner(&l, 1, Rule::Regression, RM0);
        let id = id_of(&l, 4, 5);
        learner.observe(&outputs(&l, &[(4, 5, 1.0, 1.0)]), &[1.0], &[0.01, 0.0]);
        let u = learner.commands(&l).get(id)[0];
        assert!((u - 100.0).abs() < 1e-9, "{u}");
        // a second movement, almost along the first but for a sliver across, under a control a
        // tenth larger: inverting the sliver's direction would read that tenth as 1000 per unit
        // across (a command of 400 along (1, 0.3)); it is left out instead
        learner.observe(&outputs(&l, &[(4, 5, 1.0, 1.0)]), &[1.1], &[0.01, 1e-4]);
        let mut out = [0.0; 1];
        l.for_each_connection_vector(&mut |i, g| {
            if i == id {
                assert!(learner.command_of(id, &[g[0], 0.3], &mut out));
            }
        });
        assert!(out[0] > 90.0 && out[0] < 120.0, "{}", out[0]);
    }

    #[test]
    fn command_error_takes_the_median_length_and_the_90th_percentile_error() {
        // the exact commands of the identity plant, connection k stretched by 1 + k/10: errors
        // 0, 0.1, …, 2.3 and lengths 1, 1.1, …, 3.3 over the 24 connections
        let l = lattice();
        let space = FreeSpace::all(&l).unwrap();
        let plant = LinearPlant::new(DMatrix::identity(2, 2)).unwrap();
        let mut t = CommandTable::zeros(l.connection_ids(), 2);
        let mut k = 0.0;
        l.for_each_connection_vector(&mut |id, g| {
            let s = 1.0 + k / 10.0;
            t.get_mut(id).copy_from_slice(&[s * g[0], s * g[1]]);
            k += 1.0;
        });
        let e = command_error(&l, &space, &plant, &t);
        assert_eq!(e.connections, 24);
        assert!((e.median_scale - 2.2).abs() < 1e-12, "{e:?}");
        assert!((e.p90 - 2.1).abs() < 1e-12, "{e:?}");
        assert!(
            (e.max - 2.3).abs() < 1e-12 && (e.mean - 1.15).abs() < 1e-12,
            "{e:?}"
        );
        assert!(e.mean_angle_deg < 1e-6);
    }

    #[test]
    fn a_movement_is_learned_at_its_velocity_and_a_source_gives_as_many_samples_as_asked() {
        // the identity plant: a movement east at (0.5, 0) per second makes every trained east or
        // west connection's command exactly its g_ij (f u = g), and no north or south one
        let mut rig = rig(8, LinearPlant::new(DMatrix::identity(2, 2)).unwrap());
        let l = rig.l.clone();
        let mut b = rig.babbler();
        let mut learner = new_learner(&l, 2, Rule::Hebbian, RM0);
        let good = Movement {
            before: vec![0.5, 0.5],
            control: vec![0.5, 0.0],
            after: vec![0.5625, 0.5],
            dt: 0.125,
        };
        // every other movement unusable (a stopped clock): skipped, not fatal
        let mut k = 0;
        let mut source = |_: &mut Rng| -> Result<Movement, ModelError> {
            k += 1;
            let dt = if k % 2 == 1 { 0.0 } else { good.dt };
            Ok(Movement { dt, ..good.clone() })
        };
        let done = b
            .babble_from(&mut learner, 3, &mut Rng::new(1), &mut source, &|| false)
            .unwrap();
        assert_eq!((done, learner.samples()), (3, 3));
        let c = learner.commands(&l);
        let mut trained = 0;
        l.for_each_connection_vector(&mut |id, g| {
            let u = c.get(id);
            if u.iter().all(|&x| x == 0.0) {
                return;
            }
            trained += 1;
            assert_near(u, g, 1e-9);
        });
        assert!(trained >= 4, "{trained}");
    }

    /// Model movements of `plant` from random states of the inner unit square, with controls
    /// uniform in [−1, 1]^m held for `dt`, and for each the floor of any prediction: the angle
    /// between u and its part `f⁺ f u` outside f's null space (0 for a square plant).
    fn movements_of<'p>(
        plant: &'p dyn Plant,
        dt: f64,
        floors: &'p std::cell::RefCell<Vec<f64>>,
    ) -> impl FnMut(&mut Rng) -> Result<Movement, ModelError> + 'p {
        move |rng: &mut Rng| {
            let before: Vec<f64> = (0..2).map(|_| rng.range(0.1, 0.9)).collect();
            let control: Vec<f64> = (0..plant.controls())
                .map(|_| rng.range(-1.0, 1.0))
                .collect();
            let mut after = vec![0.0; 2];
            rk4_step(plant, &before, &control, dt, &mut after);
            let mut f = DMatrix::zeros(2, plant.controls());
            plant.gain(&before, &mut f);
            let u = nalgebra::DVector::from_column_slice(&control);
            let seen = crate::model::plant::right_inverse(&f) * (&f * &u);
            floors
                .borrow_mut()
                .push(angle_deg(&control, seen.as_slice()));
            Ok(Movement {
                before,
                control,
                after,
                dt,
            })
        }
    }

    /// Babbles chunks of the given sizes from `source`, returning each chunk's prequential
    /// error.
    fn observed_errors(
        b: &mut Babbler<'_>,
        learner: &mut Learner,
        chunks: &[usize],
        source: &mut MovementSource<'_, ModelError>,
    ) -> Vec<f64> {
        let mut rng = Rng::new(7);
        chunks
            .iter()
            .map(|&per| {
                let done = b
                    .babble_from(learner, per, &mut rng, source, &|| false)
                    .unwrap();
                assert_eq!(done, per);
                learner.take_observed_error_deg().unwrap()
            })
            .collect()
    }

    fn mean(x: &[f64]) -> f64 {
        x.iter().sum::<f64>() / x.len() as f64
    }

    #[test]
    fn observed_error_falls_to_the_null_space_floor_on_the_rotation_plant() {
        let alpha = std::f64::consts::FRAC_PI_2;
        let plant = crate::model::plant::RotationPlant::new(alpha).unwrap();
        let mut rig = rig(12, crate::model::plant::RotationPlant::new(alpha).unwrap());
        let l = rig.l.clone();
        let mut b = rig.babbler();
        let mut learner = new_learner(&l, 4, Rule::Regression, RM0);
        let floors = std::cell::RefCell::new(vec![]);
        let mut source = movements_of(&plant, 1.0 / 12.0, &floors);
        let errs = observed_errors(
            &mut b,
            &mut learner,
            &[5, 20, 100, 200, 200, 200],
            &mut source,
        );
        // the first movements meet untrained connections
        assert!(errs[0] > 70.0, "{errs:?}");
        // the rotation plant is redundant (2 states, 4 controls): no prediction sees the
        // null-space half of a babbled control; the learned one falls to that floor, computed
        // from the plant independently of the learner
        let late = &floors.borrow()[325..];
        let floor = mean(late);
        assert!(floor > 30.0 && floor < 60.0, "floor {floor}");
        let last = mean(&errs[3..]);
        assert!(errs[1] < errs[0] && errs[2] < errs[1], "{errs:?}");
        assert!(last < errs[0] - 20.0, "{errs:?}");
        assert!(
            last > floor - 3.0 && last < floor + 8.0,
            "{errs:?} floor {floor}"
        );
    }

    #[test]
    fn observed_error_falls_near_zero_on_a_square_plant_and_stays_large_for_another_plants_commands(
    ) {
        let rot = |deg: f64| {
            let (s, c) = deg.to_radians().sin_cos();
            LinearPlant::new(DMatrix::from_row_slice(2, 2, &[c, -s, s, c])).unwrap()
        };
        let (a, other) = (rot(20.0), rot(140.0));
        let mut rig = rig(10, rot(20.0));
        let l = rig.l.clone();
        let mut b = rig.babbler();
        let mut learner = new_learner(&l, 2, Rule::Regression, RM0);
        let floors = std::cell::RefCell::new(vec![]);
        let errs = observed_errors(
            &mut b,
            &mut learner,
            &[5, 100, 200, 200],
            &mut movements_of(&a, 0.1, &floors),
        );
        assert!(errs[0] > 60.0, "{errs:?}");
        // what is left is the lattice's resolution of directions, a few degrees
        assert!(errs[3] < 5.0, "{errs:?}");
        // the same commands predicting the movements of a plant turned 120° further: each
        // control is off by about that angle (the learner barely moves in 20 samples after 500)
        let mut on_other = learner.clone();
        let errs_other = observed_errors(
            &mut b,
            &mut on_other,
            &[20],
            &mut movements_of(&other, 0.1, &floors),
        );
        assert!(errs_other[0] > 100.0, "{errs_other:?}");
        let errs_same = observed_errors(
            &mut b,
            &mut learner,
            &[20],
            &mut movements_of(&a, 0.1, &floors),
        );
        assert!(errs_same[0] < 5.0, "{errs_same:?}");
    }

    #[test]
    fn a_prediction_sums_the_trained_commands_by_the_interneuron_outputs() {
        let l = lattice();
        let mut learner = new_learner(&l, 2, Rule::Hebbian, RM0);
        // neuron 4 is the middle of the 3 x 3 lattice, 5 its neighbour along axis 0
        let inter = outputs(&l, &[(4, 5, 1.0, 0.5)]);
        let mut out = vec![];
        assert!(!learner.predict(&l, &inter, &mut out));
        assert_eq!(out, vec![0.0, 0.0]);
        learner.record_prediction(&l, &inter, &[1.0, 0.0]);
        assert_eq!(learner.take_observed_error_deg(), Some(90.0));
        assert_eq!(learner.take_observed_error_deg(), None);
        // trained by a movement along the connection (u = v, the identity plant), the command
        // is g_ij = (1, 0) and the prediction is the interneuron output times it
        learner.observe(&inter, &[2.0, 0.0], &[2.0, 0.0]);
        assert!(learner.predict(&l, &inter, &mut out));
        assert_near(&out, &[0.5, 0.0], 1e-12);
        learner.record_prediction(&l, &inter, &[3.0, 3.0]);
        assert!((learner.take_observed_error_deg().unwrap() - 45.0).abs() < 1e-9);
        assert_eq!(angle_deg(&[1.0, 0.0], &[0.0, 2.0]), 90.0);
        assert!((angle_deg(&[1.0, 0.0], &[-1.0, 0.0]) - 180.0).abs() < 1e-9);
    }
}
