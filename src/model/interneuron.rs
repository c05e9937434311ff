//! Interneurons (Eq. 5–8): one on each directed neighbour connection (i, j), reading the activity
//! flow `I_ij = w_ij (σ_i − σ_j)` with `w_ij = 1/|c_j − c_i|` (Eq. 6–7) and emitting `s_i I_ij`.
//!
//! Only the interneurons of the plant's blob matter for control (s_i = 0 elsewhere), so they are
//! evaluated there alone: a few dozen neurons, not the whole layer.

use super::coding::Blob;
use super::freespace::FreeSpace;
use super::grid::{dist, Discretization};

/// How far off a centre line (in spacings, along every other axis) the descent reading lets a
/// plant in or next to a partly covered cell set out along it: half the clear tube about the line
/// ([`super::obstacles::TUBE`]), so the plant stays inside the tube.
pub const ALIGN: f64 = 0.5 * super::obstacles::TUBE;

/// The output of one interneuron around the plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interneuron {
    /// Discretizing neuron i (the connection's origin).
    pub from: u32,
    /// Discretizing neuron j.
    pub to: u32,
    /// Directed connection id (for the command connections).
    pub connection: u32,
    /// Activity flow I_ij (positive when activity flows from i to j, i.e. towards the target).
    pub flow: f64,
    /// Normalised coding activity of neuron i, `s_i / s`.
    pub weight: f64,
}

/// The interneuron layer's reading of one equilibrium at the plant.
#[derive(Debug, Clone, Default)]
pub struct InterneuronOutputs {
    /// One entry per connection leaving a blob neuron into free space.
    pub units: Vec<Interneuron>,
    /// Planned speed vector `d = Σ_i (s_i/s) d_i`, `d_i = Σ_j I_ij g_ij` (Eq. 5, 8).
    pub planned: Vec<f64>,
    /// The guard's withdrawal reflexes as interneuron outputs (their connections may lead to an
    /// inactive neuron), with flows per unit of tracked speed: they are not part of `d`, and the
    /// control layer adds them after scaling `d` to the tracked speed (see [`Withdrawal`]).
    pub withdrawal: Vec<Interneuron>,
    /// Their velocity per unit of tracked speed, `Σ flow · g_ij`: a vector of size `fraction`
    /// pointing away from the wall.
    pub withdrawal_velocity: Vec<f64>,
    /// The descent reading (see [`InterneuronOutputs::compute_descent`]): the distance from the
    /// plant to the point it is steered at, which bounds the tracked speed so that one step
    /// cannot overshoot it. `None` for the blob reading.
    pub reach: Option<f64>,
    /// True when the layer found no way on: the descent reading at a neuron that has no lower
    /// active neighbour and is not the target's (a rest point of the field short of the target).
    pub stalled: bool,
}

/// What the interneuron layer reads for one tick: the discretizing layer's field and codes.
#[derive(Debug, Clone, Copy)]
pub struct Reading<'a> {
    /// The discretization.
    pub disc: &'a dyn Discretization,
    /// Its free space.
    pub space: &'a FreeSpace,
    /// The equilibrium over the active slots (only the slots the reading looks at need be set).
    pub sigma: &'a [f64],
    /// The plant's blob.
    pub blob: &'a Blob,
    /// The plant's state.
    pub state: &'a [f64],
    /// The target.
    pub target: &'a [f64],
    /// In the descent field, the slot of the target's home neuron: the descent reading; `None` =
    /// the blob reading (Eq. 8).
    pub sink: Option<usize>,
}

impl std::fmt::Debug for dyn Discretization + '_ {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Discretization({} neurons in {} dimensions)",
            self.len(),
            self.dim()
        )
    }
}

/// How the interneuron layer reads the flows.
#[derive(Debug, Clone, Copy)]
pub struct ReadSettings<'a> {
    /// Rectification of the flows.
    pub rectification: Rectification,
    /// Divisive normalisation per neuron.
    pub normalise: bool,
    /// The wall guard.
    pub guard: &'a Guard,
}

/// Directions in which the plant touches the edge of free space (the wall guard).
///
/// The blob average of Eq. 8 mixes the gradients of neurons a few spacings away, so next to the
/// boundary of free space it can point out of it, and nothing in the field stops a plant that has
/// drifted to the last active neuron's edge. The guard is a contact reflex on the interneuron
/// layer: an interneuron whose output would move the plant along a blocked direction is silenced,
/// so the planned speed (and, through the command connections, the control) has no component
/// into the wall. It acts only within half a spacing of an inactive neuron's cell or of the box,
/// along the axes, and works the same for prewired and learned commands. It does not see a
/// convex corner approached diagonally; the default obstacle margin (half a spacing of silent
/// neurons around every obstacle) is what keeps such a plant out of the obstacle itself.
///
/// Silencing alone cannot push a plant back: along a wall every remaining interneuron runs
/// parallel to it, so a command's small rotation error (learned commands, or prewired ones on a
/// plant whose gain varies within a cell) drifts the plant across the wall unopposed, and a plant
/// that has drifted past the last active cell finds every flow silenced and stalls. So the guard
/// also *withdraws* (see [`Withdrawal`]): past its home neuron's centre towards a blocked side, the
/// plant gets an extra interneuron output along the home neuron's connection on that axis, pushing
/// it back towards the centre in proportion to how far past it is.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Guard {
    /// Unit normals of the blocked half-spaces: a motion v is blocked when `v · b > 0`.
    pub blocked: Vec<Vec<f64>>,
    /// Withdrawal reflexes, at most one per blocked direction.
    pub withdrawals: Vec<Withdrawal>,
}

/// One withdrawal reflex of the [`Guard`]: an interneuron output on connection `from → to` of the
/// plant's home neuron (the active neuron nearest to it), the connection running along an axis
/// whose side beyond the home neuron is a wall (the box, or an inactive neuron).
///
/// Its velocity is `fraction · v` away from the wall, v the tracked speed, added by the control
/// layer *after* it has scaled the planned speed d to v: it does not depend on the size of d, so it
/// acts when the guard has silenced every flow (a plant that drifted past the last active cell),
/// and it cannot take over the direction when d is small. (Mixed into d before the scaling it was
/// measured to make plants bounce between a wall and the point where the guard lets go.)
/// `fraction` is how far past the home centre the plant is, in half spacings, capped at 1: zero
/// on the centre line, so a plant running down the middle of a corridor is not disturbed, and a
/// restoring push that grows with the drift (a proportional reflex: a command error of angle ε
/// settles at `fraction ≈ ε`; at the default step, a quarter spacing at speed v, one step undoes
/// half of the depth, so the reflex does not overshoot).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Withdrawal {
    /// The home neuron.
    pub from: u32,
    /// Its neighbour along the axis (active or not: the command connection exists either way).
    pub to: u32,
    /// The directed connection id.
    pub connection: u32,
    /// `(c_to − c_from) · w`, with w the unit withdrawal direction (±spacing along the axis): the
    /// flow `fraction / along` moves the plant at `fraction` along w per unit of tracked speed.
    pub along: f64,
    /// Depth past the home centre towards the wall, in half spacings, in (0, 1].
    pub fraction: f64,
}

impl Guard {
    /// The blocked axis directions at `q`: ±e_a is blocked when the point half a spacing away
    /// along it lies outside the box or nearest to an inactive neuron. (Blocking the direction to
    /// every nearby silent neuron instead was measured to stall plants in one-neuron corridors: a
    /// slightly oblique normal silences the interneurons along the corridor too.)
    pub fn at(disc: &dyn Discretization, space: &FreeSpace, q: &[f64]) -> Guard {
        let n = disc.dim();
        let mut blocked = Vec::new();
        let mut p = q.to_vec();
        for a in 0..n {
            for sign in [-1.0, 1.0] {
                p[a] = q[a] + sign * 0.5 * disc.spacing()[a];
                let outside = p[a] < disc.lower()[a] || p[a] > disc.upper()[a];
                if outside || space.slot(disc.nearest(&p)).is_none() {
                    let mut e = vec![0.0; n];
                    e[a] = sign;
                    blocked.push(e);
                }
                p[a] = q[a];
            }
        }
        let withdrawals = match home(disc, space, q) {
            Some(i) if !blocked.is_empty() => withdrawals(disc, space, q, i, &blocked),
            _ => Vec::new(),
        };
        Guard {
            blocked,
            withdrawals,
        }
    }

    /// True when a flow on connection ci → cj moves the plant along a blocked direction.
    pub fn blocks(&self, flow: f64, ci: &[f64], cj: &[f64]) -> bool {
        if flow == 0.0 || self.blocked.is_empty() {
            return false;
        }
        let glen = dist(ci, cj);
        self.blocked.iter().any(|b| {
            let along: f64 = b
                .iter()
                .zip(ci.iter().zip(cj))
                .map(|(b, (x, y))| b * (y - x))
                .sum();
            // connections perpendicular to the normal (up to rounding) are never blocked
            along.abs() > 1e-9 * glen && flow * along > 0.0
        })
    }
}

/// The active neuron nearest to `q` (its *home*): its own neuron, or (when the plant has drifted into an
/// inactive neuron's cell) the nearest active one among that neuron's neighbours.
pub fn home(disc: &dyn Discretization, space: &FreeSpace, q: &[f64]) -> Option<usize> {
    let i = disc.nearest(q);
    if space.slot(i).is_some() {
        return Some(i);
    }
    let mut c = vec![0.0; disc.dim()];
    let mut best: Option<(f64, usize)> = None;
    disc.for_each_neighbour(i, &mut |j| {
        if space.slot(j).is_none() {
            return;
        }
        disc.centre(j, &mut c);
        let d: f64 = c.iter().zip(q).map(|(x, y)| (x - y).powi(2)).sum();
        if best.is_none_or(|(b, _)| d < b) {
            best = Some((d, j));
        }
    });
    best.map(|(_, j)| j)
}

/// The withdrawal reflexes at `q` with home neuron `i`, for the blocked directions whose side
/// beyond the home neuron really is a wall (no active neighbour there: a blocked probe that only
/// says the plant itself sits in an inactive cell does not count) and past whose centre the plant
/// is.
fn withdrawals(
    disc: &dyn Discretization,
    space: &FreeSpace,
    q: &[f64],
    i: usize,
    blocked: &[Vec<f64>],
) -> Vec<Withdrawal> {
    let n = disc.dim();
    let ci = disc.centre_vec(i);
    let mut cj = vec![0.0; n];
    let mut out = Vec::new();
    for b in blocked {
        let Some(a) = b.iter().position(|x| *x != 0.0) else {
            continue;
        };
        let depth: f64 = (0..n).map(|k| b[k] * (q[k] - ci[k])).sum();
        let half = 0.5 * disc.spacing()[a];
        if depth <= 0.0 || half <= 0.0 {
            continue;
        }
        // the home neuron's connections along the axis: the one towards the wall (if any) says
        // whether there is a wall, the best aligned one carries the reflex (a signed flow moves
        // the plant either way along it)
        let mut wall = true;
        let mut best: Option<(f64, usize, usize)> = None;
        disc.for_each_connection(i, &mut |j, id| {
            disc.centre(j, &mut cj);
            let g: Vec<f64> = (0..n).map(|k| cj[k] - ci[k]).collect();
            let len = g.iter().map(|x| x * x).sum::<f64>().sqrt();
            let along_b: f64 = (0..n).map(|k| b[k] * g[k]).sum();
            // axis-aligned connections only: a diagonal one would also push along the wall
            if len == 0.0 || (along_b.abs() - len).abs() > 1e-9 * len {
                return;
            }
            if along_b > 0.0 && space.slot(j).is_some() {
                wall = false;
            }
            // w = -b, so (c_j - c_i) · w = -along_b; prefer the connection pointing away from
            // the wall (a positive flow), which is the one babbling exercised most
            let along = -along_b;
            if best.is_none_or(|(x, _, _)| along > x) {
                best = Some((along, j, id));
            }
        });
        if let (true, Some((along, j, id))) = (wall, best) {
            out.push(Withdrawal {
                from: i as u32,
                to: j as u32,
                connection: id as u32,
                along,
                fraction: (depth / half).min(1.0),
            });
        }
    }
    out
}

/// Whether interneurons pass negative flows (the paper is silent; READING-NOTES question 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Rectification {
    /// Pass I_ij as it is: with both directions' interneurons, d_i is a central difference.
    #[default]
    Signed,
    /// Pass only positive flows (max(I_ij, 0)): each interneuron reports flow in its own direction.
    Rectified,
}

impl InterneuronOutputs {
    /// Empties every reading for an `n`-D plant, keeping the buffers; `reach` starts at `reach`.
    fn reset(&mut self, n: usize, reach: Option<f64>) {
        self.units.clear();
        self.planned.clear();
        self.planned.resize(n, 0.0);
        self.withdrawal.clear();
        self.withdrawal_velocity.clear();
        self.withdrawal_velocity.resize(n, 0.0);
        self.reach = reach;
        self.stalled = false;
    }

    /// One tick of the interneuron layer: the descent reading when `reading.sink` is set, else
    /// the blob reading with `settings`.
    pub fn read(&mut self, reading: &Reading, settings: &ReadSettings) {
        match reading.sink {
            Some(sink) => self.compute_descent(
                reading.disc,
                reading.space,
                reading.sigma,
                reading.state,
                reading.target,
                sink,
            ),
            None => self.compute_guarded(
                reading.disc,
                reading.space,
                reading.sigma,
                reading.blob,
                settings,
            ),
        }
    }

    /// Reads the flows around `blob` from `sigma` (active slots).
    pub fn compute(
        &mut self,
        disc: &dyn Discretization,
        space: &FreeSpace,
        sigma: &[f64],
        blob: &Blob,
        rect: Rectification,
    ) {
        let guard = Guard::default();
        let settings = ReadSettings {
            rectification: rect,
            normalise: false,
            guard: &guard,
        };
        self.compute_guarded(disc, space, sigma, blob, &settings);
    }

    /// As [`compute`](Self::compute), with the interneurons that would push the plant along a
    /// blocked direction of `guard` silenced.
    pub fn compute_guarded(
        &mut self,
        disc: &dyn Discretization,
        space: &FreeSpace,
        sigma: &[f64],
        blob: &Blob,
        settings: &ReadSettings,
    ) {
        let (rect, normalise, guard) = (settings.rectification, settings.normalise, settings.guard);
        let n = disc.dim();
        self.reset(n, None);
        let total = blob.total();
        if total <= 0.0 {
            return;
        }
        let mut ci = vec![0.0; n];
        let mut cj = vec![0.0; n];
        for (&a, &s) in blob.slots.iter().zip(&blob.activity) {
            let i = space.neuron(a as usize);
            disc.centre(i, &mut ci);
            let sigma_i = sigma[a as usize];
            let weight = s / total;
            let first = self.units.len();
            let mut activity = 0.0;
            disc.for_each_connection(i, &mut |j, id| {
                let Some(b) = space.slot(j) else { return };
                disc.centre(j, &mut cj);
                let len = dist(&ci, &cj);
                let mut flow = (sigma_i - sigma[b]) / len;
                if rect == Rectification::Rectified {
                    flow = flow.max(0.0);
                }
                activity += flow.abs() * len;
                if guard.blocks(flow, &ci, &cj) {
                    flow = 0.0;
                }
                self.units.push(Interneuron {
                    from: i as u32,
                    to: j as u32,
                    connection: id as u32,
                    flow,
                    weight,
                });
            });
            // Divisive normalisation (the paper's footnote to Eq. 15): each neuron's interneurons
            // share one unit of output, so every blob neuron votes a direction with its coding
            // weight, and a neighbourhood with a steep field cannot drown a shallow one.
            let scale = if normalise && activity > 0.0 {
                1.0 / activity
            } else {
                1.0
            };
            for u in &mut self.units[first..] {
                u.flow *= scale;
                disc.centre(u.to as usize, &mut cj);
                for k in 0..n {
                    self.planned[k] += weight * u.flow * (cj[k] - ci[k]);
                }
            }
        }
        for w in &guard.withdrawals {
            if w.along == 0.0 {
                continue;
            }
            let flow = w.fraction / w.along;
            disc.centre(w.from as usize, &mut ci);
            disc.centre(w.to as usize, &mut cj);
            for k in 0..n {
                self.withdrawal_velocity[k] += flow * (cj[k] - ci[k]);
            }
            self.withdrawal.push(Interneuron {
                from: w.from,
                to: w.to,
                connection: w.connection,
                flow,
                weight: 1.0,
            });
        }
    }
}

/// The connections of neuron `i` along the axes: `[axis][0]` towards lower coordinates, `[1]`
/// towards higher ones, as `(neighbour, connection id)`.
fn axis_connections(disc: &dyn Discretization, i: usize) -> Vec<[Option<(usize, usize)>; 2]> {
    let n = disc.dim();
    let h = disc.spacing();
    let ci = disc.centre_vec(i);
    let mut cj = vec![0.0; n];
    let mut out = vec![[None, None]; n];
    disc.for_each_connection(i, &mut |j, id| {
        disc.centre(j, &mut cj);
        let mut axis = None;
        for a in 0..n {
            let d = cj[a] - ci[a];
            if d.abs() > 1e-9 * h[a] {
                if axis.is_some() {
                    return; // not along one axis
                }
                axis = Some((a, usize::from(d > 0.0)));
            }
        }
        if let Some((a, side)) = axis {
            out[a][side] = Some((j, id));
        }
    });
    out
}

impl InterneuronOutputs {
    /// The *descent* reading: the interneurons of the plant's home neuron H (the active neuron
    /// whose cell holds the plant) steer it down the field towards its lower neighbours.
    ///
    /// Along each axis the interneuron with the larger positive flow out of H is the axis's
    /// candidate; candidates join, strongest first, while every cell of the box they span (H
    /// stepped along any subset of the joined axes) is active and lower than H, so the plant
    /// never cuts the corner of a silent cell and every cell it can enter is lower. With flows
    /// `f_a` of the joined axes and `f_max` the strongest, the plant is steered at the point
    /// `P = q + Σ_a (f_a / f_max) g_a`: along the flow-weighted gradient from wherever the plant
    /// is in H (steering from H's centre instead pulls the plant back towards the centre line at
    /// every cell, and was measured to make paths 2–3 % longer). The plant lies in H's cell and P
    /// at most one spacing further along the joined axes only, so the segment from the plant to P
    /// lies in the box of joined cells, and a step that does not overshoot P stays in free
    /// space; the tracked speed is bounded by [`Self::reach`] so that it cannot. Each cell the
    /// plant enters is lower than the last, so it reaches the target's
    /// neuron `sink` after finitely many cells; there it is steered at the target itself. A plant
    /// outside its home's cell (in a silent neuron's cell) is steered at the home's centre first.
    ///
    /// A cell partly covered by an obstacle ([`FreeSpace::is_partial`]) is passed along its centre
    /// lines only, since only the tubes about them are known to be clear
    /// ([`super::obstacles::Coverage::Connected`]): when H or the strongest candidate is partly
    /// covered, no other candidate joins, and the plant is steered at the candidate's centre once
    /// it is within [`ALIGN`] spacings of the line from H's centre to it, and before that at H's
    /// centre (H partly covered) or at the middle of the face between the two (H wholly free).
    /// Cut connections are never candidates, and the blend joins wholly free cells only. At a
    /// partly covered target neuron the plant goes by its centre to the target.
    ///
    /// The displacement `P − q` is carried by one interneuron per axis on H's connection along
    /// that axis (the command connections turn it into a control like any flow); `planned` is
    /// that displacement.
    #[allow(clippy::too_many_arguments)]
    pub fn compute_descent(
        &mut self,
        disc: &dyn Discretization,
        space: &FreeSpace,
        sigma: &[f64],
        q: &[f64],
        target: &[f64],
        sink: usize,
    ) {
        let n = disc.dim();
        self.reset(n, Some(0.0));
        let Some(home) = home(disc, space, q) else {
            self.stalled = true;
            return;
        };
        let hs = space.slot(home).expect("home is active");
        let h = disc.spacing();
        let ch = disc.centre_vec(home);
        let axes = axis_connections(disc, home);
        let inside = (0..n).all(|a| (q[a] - ch[a]).abs() <= 0.5 * h[a] * (1.0 + 1e-9));
        // within ALIGN spacings of the home's centre line along `axis` (of its centre: None)
        let aligned = |axis: Option<usize>| {
            (0..n)
                .filter(|&b| Some(b) != axis)
                .all(|b| (q[b] - ch[b]).abs() <= ALIGN * h[b] * (1.0 + 1e-9))
        };
        let partial = space.is_partial(hs);
        let goal: Vec<f64> = if hs == sink {
            // through a partly covered cell by its centre
            if partial && !aligned(None) {
                ch.clone()
            } else {
                target.to_vec()
            }
        } else if !inside {
            ch.clone()
        } else {
            let sh = sigma[hs];
            // the best downhill interneuron along each axis: (flow, axis, side, slot)
            let mut cand: Vec<(f64, usize, usize, usize)> = Vec::new();
            for (a, conns) in axes.iter().enumerate() {
                let mut best: Option<(f64, usize, usize, usize)> = None;
                for (side, c) in conns.iter().enumerate() {
                    let Some((j, _)) = c else { continue };
                    let Some(b) = space.slot(*j) else { continue };
                    if !space.linked(hs, b) {
                        continue; // a step along it would cut through an obstacle
                    }
                    let flow = (sh - sigma[b]) / h[a];
                    if flow > 0.0 && best.is_none_or(|x| flow > x.0) {
                        best = Some((flow, a, side, b));
                    }
                }
                cand.extend(best);
            }
            cand.sort_by(|x, y| y.0.total_cmp(&x.0));
            let Some(&(_, a0, side0, b0)) = cand.first() else {
                // no lower neighbour: a rest point short of the target
                self.stalled = true;
                return;
            };
            let step = |a: usize, side: usize| if side == 1 { h[a] } else { -h[a] };
            if partial || space.is_partial(b0) {
                // a partly covered cell is passed along its centre lines: first onto the line
                // (at the home's centre, or at the middle of the face when the home is wholly
                // free), then straight along it to the next centre
                let mut g = ch.clone();
                if aligned(Some(a0)) {
                    g[a0] += step(a0, side0);
                } else if !partial {
                    g[a0] += 0.5 * step(a0, side0);
                }
                g
            } else {
                let mut joined: Vec<(f64, usize, usize)> = Vec::new();
                let mut p = vec![0.0; n];
                for (f, a, side, _) in cand {
                    // at most 2^12 cells to check per tick
                    if joined.len() >= 12 {
                        break;
                    }
                    let ok = (0..1usize << joined.len()).all(|subset| {
                        p.copy_from_slice(&ch);
                        p[a] += step(a, side);
                        for (k, &(_, b, s)) in joined.iter().enumerate() {
                            if subset & (1 << k) != 0 {
                                p[b] += step(b, s);
                            }
                        }
                        lower_whole_cell(disc, space, sigma, &p, sh)
                    });
                    if ok {
                        joined.push((f, a, side));
                    }
                }
                let Some(&(fmax, _, _)) = joined.first() else {
                    self.stalled = true; // not reached: the strongest candidate is whole and lower
                    return;
                };
                // from the plant itself, so that it follows the flow-weighted gradient rather
                // than being pulled back towards H's centre line at every cell
                let mut g = q.to_vec();
                for &(f, a, side) in &joined {
                    g[a] += (f / fmax) * step(a, side);
                }
                g
            }
        };
        let mut reach2 = 0.0;
        let ci = &ch;
        let mut cj = vec![0.0; n];
        for a in 0..n {
            let d = goal[a] - q[a];
            reach2 += d * d;
            if d == 0.0 {
                continue;
            }
            // the connection along a in the direction of d into an active neuron if there is one,
            // else the other active one, else any (its command connection exists all the same)
            let want = usize::from(d > 0.0);
            let active = |c: Option<(usize, usize)>| c.filter(|(j, _)| space.slot(*j).is_some());
            let Some((j, id)) = active(axes[a][want])
                .or(active(axes[a][1 - want]))
                .or(axes[a][want])
                .or(axes[a][1 - want])
            else {
                continue; // a one-neuron axis: nothing moves the plant along it
            };
            disc.centre(j, &mut cj);
            let g = cj[a] - ci[a];
            self.units.push(Interneuron {
                from: home as u32,
                to: j as u32,
                connection: id as u32,
                flow: d / g,
                weight: 1.0,
            });
            self.planned[a] += d;
        }
        self.reach = Some(reach2.sqrt());
    }
}

/// True when the neuron whose centre is `p` exists, is active, wholly free and lower than `than`.
fn lower_whole_cell(
    disc: &dyn Discretization,
    space: &FreeSpace,
    sigma: &[f64],
    p: &[f64],
    than: f64,
) -> bool {
    let (lo, up, h) = (disc.lower(), disc.upper(), disc.spacing());
    if p.iter().enumerate().any(|(a, x)| *x < lo[a] || *x > up[a]) {
        return false;
    }
    let j = disc.nearest(p);
    let cj = disc.centre_vec(j);
    let same = (0..p.len()).all(|a| (cj[a] - p[a]).abs() <= 1e-6 * h[a]);
    same && space
        .slot(j)
        .is_some_and(|b| sigma[b] < than && !space.is_partial(b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Lattice;

    /// A 3×3 lattice over [0, 3]², σ chosen by hand, neuron (x, y) at index x + 3y.
    fn space(silent: &[usize]) -> (Lattice, FreeSpace) {
        masked(&[3.0, 3.0], silent)
    }

    /// A 3×3 lattice over [0, upper] with the neurons `silent` inactive.
    fn masked(upper: &[f64], silent: &[usize]) -> (Lattice, FreeSpace) {
        let l = Lattice::new(&[0.0, 0.0], upper, &[3, 3], false).unwrap();
        let mut mask = vec![true; 9];
        for &i in silent {
            mask[i] = false;
        }
        let f = FreeSpace::new(&l, &mask).unwrap();
        (l, f)
    }

    /// Read settings: signed flows, `normalise`, `guard`.
    fn read_settings(guard: &Guard, normalise: bool) -> ReadSettings<'_> {
        ReadSettings {
            rectification: Rectification::Signed,
            normalise,
            guard,
        }
    }

    /// A blob of the given (neuron, activity) pairs.
    fn blob_of(f: &FreeSpace, neurons: &[(usize, f64)]) -> Blob {
        Blob {
            slots: neurons
                .iter()
                .map(|&(i, _)| f.slot(i).unwrap() as u32)
                .collect(),
            activity: neurons.iter().map(|&(_, s)| s).collect(),
            component: 0,
        }
    }

    fn sigma_of(l: &Lattice, f: &FreeSpace, by_neuron: &[f64; 9]) -> Vec<f64> {
        let _ = l;
        (0..f.len()).map(|a| by_neuron[f.neuron(a)]).collect()
    }

    /// A field over the 3×3 lattice falling towards the corner neuron 8.
    const FALLING: [f64; 9] = [9.0, 8.0, 7.0, 8.0, 6.0, 4.0, 7.0, 5.0, 0.0];

    /// The descent from `q` towards `target` on the field `by_neuron` over `space(silent)`, the
    /// sink on neuron `sink`; the lattice, free space and field are returned for further readings.
    fn descend(
        silent: &[usize],
        by_neuron: &[f64; 9],
        q: &[f64],
        target: &[f64],
        sink: usize,
    ) -> (Lattice, FreeSpace, Vec<f64>, InterneuronOutputs) {
        let (l, f) = space(silent);
        let s = sigma_of(&l, &f, by_neuron);
        let mut out = InterneuronOutputs::default();
        out.compute_descent(&l, &f, &s, q, target, f.slot(sink).unwrap());
        (l, f, s, out)
    }

    #[test]
    fn descent_blends_the_lower_neighbours_along_the_flow_weighted_gradient() {
        // from the centre (1, 1) = neuron 4: east (5) falls by 2, north (7) by 1, the corner (8)
        // lowest; the sink elsewhere (neuron 8)
        let q = [1.5, 1.5];
        let (_, _, _, out) = descend(&[], &FALLING, &q, &[2.5, 2.5], 8);
        assert!(!out.stalled);
        // P = q + (f_e / f_max) e_x + (f_n / f_max) e_y = (2.5, 2.0): the steps are 1 spacing
        assert!((out.planned[0] - 1.0).abs() < 1e-12, "{:?}", out.planned);
        assert!((out.planned[1] - 0.5).abs() < 1e-12, "{:?}", out.planned);
        assert_eq!(out.reach, Some((1.25f64).sqrt()));
    }

    #[test]
    fn descent_never_cuts_the_corner_of_a_silent_cell() {
        // the corner (2, 2) is silent: east and north are both lower, but the plant must not
        // head between them across the silent cell's corner; it takes the stronger one alone
        let (l, f, s, mut out) = descend(&[8], &FALLING, &[1.5, 1.5], &[2.5, 0.5], 2);
        assert_eq!(out.planned, vec![1.0, 0.0]);
        // off the centre line the plant keeps its offset: one spacing east of where it is, which
        // stays in the row of H and its east neighbour
        out.compute_descent(&l, &f, &s, &[1.2, 1.8], &[2.5, 0.5], f.slot(2).unwrap());
        assert!((out.planned[0] - 1.0).abs() < 1e-12 && out.planned[1] == 0.0);
    }

    #[test]
    fn descent_passes_a_partly_covered_cell_along_its_centre_line_and_never_a_cut_connection() {
        use crate::model::freespace::Layout;
        // east of the home neuron 4 the neighbour 5 is partly covered; 4–7 is cut
        let l = Lattice::new(&[0.0, 0.0], &[3.0, 3.0], &[3, 3], false).unwrap();
        let mut partial = vec![false; 9];
        partial[5] = true;
        let layout = Layout {
            mask: vec![true; 9],
            partial,
            cut: vec![(4, 7)],
        };
        let f = FreeSpace::with_layout(&l, &layout).unwrap();
        assert!(f.is_partial(f.slot(5).unwrap()) && !f.linked(4, 7));
        let s = sigma_of(&l, &f, &FALLING);
        let mut out = InterneuronOutputs::default();
        let sink = f.slot(8).unwrap();
        // off the line 4–5 by 0.3: to the middle of the face (2, 1.5) first, not into 5 yet, and
        // north (7, lower than 4) is not joined: its connection is cut
        out.compute_descent(&l, &f, &s, &[1.3, 1.8], &[2.5, 2.5], sink);
        assert!((out.planned[0] - 0.7).abs() < 1e-12 && (out.planned[1] + 0.3).abs() < 1e-12);
        // within ALIGN of the line: at 5's centre
        let q = [1.7, 1.5 + 0.5 * ALIGN];
        out.compute_descent(&l, &f, &s, &q, &[2.5, 2.5], sink);
        assert!((q[0] + out.planned[0] - 2.5).abs() < 1e-12);
        assert!((q[1] + out.planned[1] - 1.5).abs() < 1e-12);
        // in 5 (partly covered), off its centre: to the centre before turning north to 8
        out.compute_descent(&l, &f, &s, &[2.3, 1.5], &[2.5, 2.5], sink);
        assert!((out.planned[0] - 0.2).abs() < 1e-12 && out.planned[1].abs() < 1e-12);
        out.compute_descent(&l, &f, &s, &[2.5, 1.5], &[2.5, 2.5], sink);
        assert!(out.planned[0].abs() < 1e-12 && (out.planned[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn descent_heads_for_the_target_on_its_neuron_and_stalls_only_at_a_false_minimum() {
        // on the sink's neuron: straight at the target
        let (l, f, _, mut out) = descend(&[], &FALLING, &[2.2, 2.9], &[2.6, 2.5], 8);
        assert!((out.planned[0] - 0.4).abs() < 1e-12 && (out.planned[1] + 0.4).abs() < 1e-12);
        assert!(!out.stalled);
        // neuron 0 made a local minimum that is not the sink: the layer says it is stalled
        let s = sigma_of(&l, &f, &[-1.0, 8.0, 7.0, 8.0, 6.0, 4.0, 7.0, 5.0, 0.0]);
        out.compute_descent(&l, &f, &s, &[0.5, 0.5], &[2.5, 2.5], f.slot(8).unwrap());
        assert!(out.stalled);
        assert!(out.units.is_empty());
    }

    #[test]
    fn descent_units_carry_the_displacement_through_the_home_neurons_connections() {
        let q = [1.3, 1.6];
        let (l, _, _, out) = descend(&[], &FALLING, &q, &[2.5, 2.5], 8);
        let mut v = [0.0; 2];
        for u in &out.units {
            assert_eq!(u.from, 4);
            let (ci, cj) = (l.centre_vec(4), l.centre_vec(u.to as usize));
            for k in 0..2 {
                v[k] += u.weight * u.flow * (cj[k] - ci[k]);
            }
        }
        assert!((v[0] - out.planned[0]).abs() < 1e-12 && (v[1] - out.planned[1]).abs() < 1e-12);
    }

    /// The id of connection i → j on `disc`.
    fn id_of(disc: &dyn Discretization, i: usize, j: usize) -> u32 {
        let mut found = None;
        disc.for_each_connection(i, &mut |k, id| {
            if k == j {
                found = Some(id as u32);
            }
        });
        found.expect("neighbours")
    }

    #[test]
    fn the_guard_blocks_the_box_within_half_a_spacing_and_withdraws_in_proportion() {
        let (l, f) = space(&[]);
        // 0.2 from the west edge: only west is blocked; the plant is 0.3 past its home 3's
        // centre (0.5, 1.5) towards the wall, 0.6 half spacings
        let g = Guard::at(&l, &f, &[0.2, 1.5]);
        assert_eq!(g.blocked, vec![vec![-1.0, 0.0]]);
        assert_eq!(
            g.withdrawals,
            vec![Withdrawal {
                from: 3,
                to: 4,
                connection: id_of(&l, 3, 4),
                along: 1.0,
                fraction: 0.6,
            }]
        );
        // half a spacing and a little from the edge, or exactly half a spacing (the probe on
        // the box's face is inside): nothing blocked, nothing withdrawn
        assert_eq!(Guard::at(&l, &f, &[0.55, 1.5]), Guard::default());
        assert_eq!(Guard::at(&l, &f, &[0.5, 1.5]), Guard::default());
        assert_eq!(Guard::at(&l, &f, &[2.5, 1.5]), Guard::default());
        // the probes reach half a spacing along each axis: 0.25 along x, 1 along y here
        let (l2, f2) = uneven(&[]);
        let g = Guard::at(&l2, &f2, &[0.3, 0.5]);
        assert_eq!(g.blocked, vec![vec![0.0, -1.0]]);
        let g = Guard::at(&l2, &f2, &[1.3, 3.0]);
        assert_eq!(g.blocked, vec![vec![1.0, 0.0]]);
        // the north-east corner: both blocked, each withdrawal capped at one half spacing
        let g = Guard::at(&l, &f, &[2.8, 2.99]);
        assert_eq!(g.blocked, vec![vec![1.0, 0.0], vec![0.0, 1.0]]);
        let w: Vec<(u32, u32, f64)> = g
            .withdrawals
            .iter()
            .map(|w| (w.from, w.to, w.fraction))
            .collect();
        assert_eq!(w.len(), 2);
        assert_eq!((w[0].0, w[0].1), (8, 7));
        assert!((w[0].2 - 0.6).abs() < 1e-12, "{w:?}");
        assert_eq!((w[1].0, w[1].1), (8, 5));
        assert!((w[1].2 - 0.98).abs() < 1e-12, "{w:?}");
    }

    #[test]
    fn the_guard_blocks_silent_neighbours_and_withdraws_only_from_a_real_wall() {
        // neuron 5 = (2, 1) silent: east of the centre neuron 4 is a wall
        let (l, f) = space(&[5]);
        let g = Guard::at(&l, &f, &[1.8, 1.5]);
        assert_eq!(g.blocked, vec![vec![1.0, 0.0]]);
        assert_eq!(g.withdrawals.len(), 1);
        let w = g.withdrawals[0];
        // the reflex rides the connection away from the wall, 4 → 3
        assert_eq!((w.from, w.to, w.connection), (4, 3, id_of(&l, 4, 3)));
        assert!((w.along - 1.0).abs() < 1e-12 && (w.fraction - 0.6).abs() < 1e-12);
        // 5 and 8 silent, the plant drifted into 5's cell: home is 4; east is a wall (capped
        // at 1), south and north probes land in silent cells but beyond 4 to the north lies the
        // active 7, and the plant is not past 4's centre southwards: one withdrawal only
        let (l, f) = space(&[5, 8]);
        let g = Guard::at(&l, &f, &[2.2, 1.7]);
        assert_eq!(
            g.blocked,
            vec![vec![1.0, 0.0], vec![0.0, -1.0], vec![0.0, 1.0]]
        );
        assert_eq!(g.withdrawals.len(), 1, "{:?}", g.withdrawals);
        assert_eq!((g.withdrawals[0].from, g.withdrawals[0].to), (4, 3));
        assert_eq!(g.withdrawals[0].fraction, 1.0);
    }

    #[test]
    fn a_blocked_direction_silences_only_flows_that_move_along_it() {
        let g = Guard {
            blocked: vec![vec![1.0, 0.0]],
            withdrawals: Vec::new(),
        };
        let o = [0.0, 0.0];
        assert!(g.blocks(0.5, &o, &[1.0, 0.0]));
        assert!(g.blocks(-0.5, &o, &[-1.0, 0.0]));
        assert!(!g.blocks(-0.5, &o, &[1.0, 0.0]));
        assert!(!g.blocks(0.0, &o, &[1.0, 0.0]));
        assert!(!g.blocks(0.5, &o, &[0.0, 1.0]));
        assert!(g.blocks(0.5, &o, &[1.0, 1.0]));
        // perpendicular up to rounding is never blocked, a real component is
        assert!(!g.blocks(0.5, &o, &[1e-12, 1.0]));
        assert!(g.blocks(0.5, &o, &[1e-6, 1.0]));
        assert!(!Guard::default().blocks(0.5, &o, &[1.0, 0.0]));
    }

    #[test]
    fn home_is_the_own_neuron_or_the_nearest_active_neighbour() {
        let (l, f) = space(&[5]);
        assert_eq!(home(&l, &f, &[1.4, 1.6]), Some(4));
        // in 5's cell, nearer to 8's centre (2.5, 2.5) than to 4's (1.5, 1.5)
        assert_eq!(home(&l, &f, &[2.4, 1.9]), Some(8));
        assert_eq!(home(&l, &f, &[2.0, 1.5]), Some(4));
        // every neighbour of the corner neuron 0 silent: no home
        let (l, f) = space(&[0, 1, 3]);
        assert_eq!(home(&l, &f, &[0.5, 0.5]), None);
        let mut out = InterneuronOutputs::default();
        out.compute_descent(&l, &f, &[0.0; 6], &[0.5, 0.5], &[2.5, 2.5], 5);
        assert!(out.stalled && out.units.is_empty() && out.reach == Some(0.0));
    }

    /// A 3×3 lattice over [0, 1.5] × [0, 6]: spacings 0.5 and 2, so that flows and lengths differ.
    fn uneven(silent: &[usize]) -> (Lattice, FreeSpace) {
        masked(&[1.5, 6.0], silent)
    }

    /// A blob on neurons 4 and 5 with activities 3 and 1.
    fn blob(f: &FreeSpace) -> Blob {
        blob_of(f, &[(4, 3.0), (5, 1.0)])
    }

    /// (to, flow, weight) of the units leaving `from`.
    /// Asserts the planned speed vector of a 2-D reading.
    fn assert_planned(out: &InterneuronOutputs, want: [f64; 2]) {
        assert!(
            close(out.planned[0], want[0]) && close(out.planned[1], want[1]),
            "{:?} vs {want:?}",
            out.planned
        );
    }

    /// Asserts neuron `from`'s interneurons lead to `to` (in order) with `flows`, all of `weight`.
    fn assert_units(out: &InterneuronOutputs, from: u32, to: &[u32], flows: &[f64], weight: f64) {
        let u = units_of(out, from);
        assert_eq!(u.iter().map(|u| u.0).collect::<Vec<_>>(), to, "{u:?}");
        for (u, &want) in u.iter().zip(flows) {
            assert!(close(u.1, want) && close(u.2, weight), "{u:?}");
        }
    }

    fn units_of(out: &InterneuronOutputs, from: u32) -> Vec<(u32, f64, f64)> {
        let mut v: Vec<_> = out
            .units
            .iter()
            .filter(|u| u.from == from)
            .map(|u| (u.to, u.flow, u.weight))
            .collect();
        v.sort_by_key(|x| x.0);
        v
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn the_blob_reading_weights_each_flow_by_its_neurons_share_of_the_code() {
        // neuron 3 silent: 4's interneurons go to 1, 5, 7 only
        let (l, f) = uneven(&[3]);
        let s = sigma_of(&l, &f, &[0.0, 6.0, 0.0, 0.0, 10.0, 8.0, 0.0, 9.0, 4.0]);
        let mut out = InterneuronOutputs::default();
        out.compute(&l, &f, &s, &blob(&f), Rectification::Signed);
        // I_ij = (σ_i − σ_j) / |c_j − c_i|: along x the spacing is 0.5, along y 2
        assert_units(
            &out,
            4,
            &[1, 5, 7],
            &[(10.0 - 6.0) / 2.0, (10.0 - 8.0) / 0.5, (10.0 - 9.0) / 2.0],
            0.75,
        );
        // 5 → 2, 4, 8 with weight 1/4; 5 → 4 flows back (negative)
        assert_units(
            &out,
            5,
            &[2, 4, 8],
            &[(8.0 - 0.0) / 2.0, (8.0 - 10.0) / 0.5, (8.0 - 4.0) / 2.0],
            0.25,
        );
        // d = Σ_i (s_i / s) Σ_j I_ij g_ij
        let d = [
            0.75 * (4.0 * 0.5) + 0.25 * (-4.0 * -0.5),
            0.75 * (-2.0 * 2.0 + 0.5 * 2.0) + 0.25 * (-4.0 * 2.0 + 2.0 * 2.0),
        ];
        assert_planned(&out, [d[0], d[1]]);
        assert!(out.reach.is_none() && !out.stalled && out.withdrawal.is_empty());
        // rectified: only flows in the interneuron's own direction pass
        out.compute(&l, &f, &s, &blob(&f), Rectification::Rectified);
        assert!(close(units_of(&out, 5)[1].1, 0.0));
        assert!(close(units_of(&out, 4)[1].1, 4.0));
        assert!(close(out.planned[0], 0.75 * 4.0 * 0.5), "{:?}", out.planned);
        // an empty blob reads nothing, and clears the last reading
        let empty = blob_of(&f, &[]);
        out.compute(&l, &f, &s, &empty, Rectification::Signed);
        assert!(out.units.is_empty() && out.planned == vec![0.0, 0.0]);
    }

    #[test]
    fn normalisation_gives_each_neuron_one_unit_of_output_and_the_guard_silences() {
        let (l, f) = uneven(&[3]);
        let s = sigma_of(&l, &f, &[0.0, 6.0, 0.0, 0.0, 10.0, 8.0, 0.0, 9.0, 4.0]);
        let guard = Guard {
            blocked: vec![vec![1.0, 0.0]],
            withdrawals: vec![Withdrawal {
                from: 4,
                to: 3,
                connection: id_of(&l, 4, 3),
                along: 0.5,
                fraction: 0.25,
            }],
        };
        let settings = read_settings(&guard, true);
        let mut out = InterneuronOutputs::default();
        out.compute_guarded(&l, &f, &s, &blob(&f), &settings);
        // 4's activity Σ |I_ij| |g_ij| = 4 + 2 + 1 = 7 (counted before the guard silences 4 → 5)
        let u4 = units_of(&out, 4);
        assert!(close(u4[0].1, 4.0 / 2.0 / 7.0), "{u4:?}");
        assert!(close(u4[1].1, 0.0), "{u4:?}");
        assert!(close(u4[2].1, 0.5 / 7.0), "{u4:?}");
        // 5: 8 + 2 + 4 = 14; the negative flow on 5 → 4 would move the plant east: silenced
        let u5 = units_of(&out, 5);
        assert!(close(u5[0].1, 4.0 / 14.0) && close(u5[1].1, 0.0), "{u5:?}");
        assert!(close(u5[2].1, 2.0 / 14.0), "{u5:?}");
        // the withdrawal: flow fraction / along, velocity fraction along −x, outside d
        assert_eq!(out.withdrawal.len(), 1);
        assert!(close(out.withdrawal[0].flow, 0.5) && out.withdrawal[0].weight == 1.0);
        assert!(close(out.withdrawal_velocity[0], -0.25) && close(out.withdrawal_velocity[1], 0.0));
        let d1 = 0.75 * (2.0 / 7.0 * -2.0 + 0.5 / 7.0 * 2.0)
            + 0.25 * (4.0 / 14.0 * -2.0 + 2.0 / 14.0 * 2.0);
        assert_planned(&out, [0.0, d1]);
        // a withdrawal of no length is ignored
        let flat = Guard {
            blocked: Vec::new(),
            withdrawals: vec![Withdrawal {
                along: 0.0,
                ..guard.withdrawals[0]
            }],
        };
        out.compute_guarded(&l, &f, &s, &blob(&f), &read_settings(&flat, true));
        assert!(out.withdrawal.is_empty() && out.withdrawal_velocity == vec![0.0, 0.0]);
    }

    #[test]
    fn a_reading_is_the_descent_with_a_sink_and_the_blob_reading_without() {
        let (l, f) = space(&[]);
        let s = sigma_of(&l, &f, &FALLING);
        let b = blob_of(&f, &[(4, 1.0)]);
        let guard = Guard::default();
        let settings = read_settings(&guard, false);
        let mut reading = Reading {
            disc: &l,
            space: &f,
            sigma: &s,
            blob: &b,
            state: &[1.5, 1.5],
            target: &[2.5, 2.5],
            sink: None,
        };
        let mut out = InterneuronOutputs::default();
        out.read(&reading, &settings);
        assert_eq!(out.units.len(), 4);
        assert!(out.reach.is_none());
        reading.sink = f.slot(8);
        out.read(&reading, &settings);
        assert_eq!(out.planned, vec![1.0, 0.5]);
        assert!(out.reach.is_some());
        let disc: &dyn Discretization = &l;
        assert_eq!(
            format!("{disc:?}"),
            "Discretization(9 neurons in 2 dimensions)"
        );
    }

    #[test]
    fn descent_from_a_silent_cell_heads_for_the_home_centre_first() {
        let (_, _, _, out) = descend(&[5], &FALLING, &[2.2, 1.4], &[2.5, 2.5], 8);
        assert_planned(&out, [-0.7, 0.1]);
        // the x-step rides 4 → 3 (its eastern neighbour is silent), the y-step 4 → 7
        let u: Vec<(u32, u32)> = out.units.iter().map(|u| (u.from, u.to)).collect();
        assert_eq!(u, vec![(4, 3), (4, 7)]);
        assert!(close(out.units[0].flow, 0.7) && close(out.units[1].flow, 0.1));
        assert!(close(out.reach.unwrap(), (0.49f64 + 0.01).sqrt()));
    }

    #[test]
    fn descent_joins_at_most_twelve_axes() {
        // 13 axes of two neurons: from the all-low corner every neighbour is lower, so without
        // the bound the plant would be steered along all 13 at a cost of 2^13 cell checks
        let n = 13;
        let l = Lattice::new(&[0.0; 13], &[2.0; 13], &[2; 13], false).unwrap();
        let f = FreeSpace::new(&l, &vec![true; l.len()]).unwrap();
        let s: Vec<f64> = (0..f.len())
            .map(|a| -(f.neuron(a).count_ones() as f64))
            .collect();
        let mut out = InterneuronOutputs::default();
        let q = vec![0.5; n];
        out.compute_descent(&l, &f, &s, &q, &[1.5; 13], f.slot(l.len() - 1).unwrap());
        assert!(!out.stalled);
        let moved = out.planned.iter().filter(|&&d| d != 0.0).count();
        assert_eq!(moved, 12, "{:?}", out.planned);
        assert!(out.planned.iter().all(|&d| d == 0.0 || close(d, 1.0)));
    }

    #[test]
    fn withdrawals_measure_depth_in_half_spacings_of_their_own_axis() {
        // spacings 0.5 and 2; the plant in the north-west corner neuron 6 at (0.25, 5)
        let (l, f) = uneven(&[]);
        let g = Guard::at(&l, &f, &[0.1, 5.5]);
        assert_eq!(g.blocked, vec![vec![-1.0, 0.0], vec![0.0, 1.0]]);
        let w: Vec<(u32, u32, f64, f64)> = g
            .withdrawals
            .iter()
            .map(|w| (w.from, w.to, w.along, w.fraction))
            .collect();
        // west: 0.15 past the centre of a half spacing of 0.25; north: 0.5 of 1
        assert_eq!(w.len(), 2, "{w:?}");
        assert_eq!((w[0].0, w[0].1), (6, 7));
        assert!(close(w[0].2, 0.5) && close(w[0].3, 0.6), "{w:?}");
        assert_eq!((w[1].0, w[1].1), (6, 3));
        assert!(close(w[1].2, 2.0) && close(w[1].3, 0.5), "{w:?}");
    }

    #[test]
    fn a_withdrawal_needs_a_wall_and_the_plant_past_the_centre_and_rides_away_from_it() {
        // neuron 1 silent, the plant in its cell: home is 0; east and south probes are blocked,
        // the plant is past 0's centre eastwards but not southwards: one withdrawal, along 0 → 1
        // (the only x-connection of 0), pushing west
        let (l, f) = space(&[1]);
        let g = Guard::at(&l, &f, &[1.3, 0.6]);
        assert_eq!(g.blocked, vec![vec![1.0, 0.0], vec![0.0, -1.0]]);
        assert_eq!(g.withdrawals.len(), 1, "{:?}", g.withdrawals);
        let w = g.withdrawals[0];
        assert_eq!((w.from, w.to, w.along, w.fraction), (0, 1, -1.0, 1.0));
        // a wall to the west (3 silent): of 4's two x-connections the one pointing away, 4 → 5
        let (l, f) = space(&[3]);
        let g = Guard::at(&l, &f, &[1.2, 1.5]);
        assert_eq!(g.blocked, vec![vec![-1.0, 0.0]]);
        let w = g.withdrawals[0];
        assert_eq!((w.from, w.to, w.along), (4, 5, 1.0));
        assert!(close(w.fraction, 0.6));
    }

    #[test]
    fn with_diagonal_neighbours_only_axis_connections_say_whether_there_is_a_wall() {
        // 5 silent; 4's diagonal neighbours 2 and 8 east of it are active, but the wall east of 4
        // is a wall all the same, and the reflex rides the axis connection 4 → 3
        let l = Lattice::new(&[0.0, 0.0], &[3.0, 3.0], &[3, 3], true).unwrap();
        let mut mask = vec![true; 9];
        mask[5] = false;
        let f = FreeSpace::new(&l, &mask).unwrap();
        let g = Guard::at(&l, &f, &[1.8, 1.5]);
        assert_eq!(g.blocked, vec![vec![1.0, 0.0]]);
        assert_eq!(g.withdrawals.len(), 1, "{:?}", g.withdrawals);
        assert_eq!((g.withdrawals[0].from, g.withdrawals[0].to), (4, 3));
        assert_eq!(g.withdrawals[0].along, 1.0);
    }

    #[test]
    fn axis_alignment_is_judged_relative_to_the_connection_length() {
        // two neurons 1e5 apart, off the x axis by 0.0447: |g| exceeds its x component by 1e-8,
        // far below 1e-9 of the length: an x connection
        let d = crate::model::grid::GraphDiscretization::new(
            2,
            vec![0.0, 0.0, 1e5, 0.0447],
            vec![vec![1], vec![0]],
            &[-1.0, -1.0],
            &[1e5 + 1.0, 1.0],
            &[1.0, 1.0],
        )
        .unwrap();
        let f = FreeSpace::new(&d, &[true, true]).unwrap();
        let w = withdrawals(&d, &f, &[-0.1, 0.0], 0, &[vec![-1.0, 0.0]]);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(close(w[0].fraction, 0.2) && w[0].to == 1);
        // the guard's tolerance likewise: a component along the normal of 5e-7 on a connection
        // of length 1e-3 blocks, on one of length 1e3 it does not (wherever the neuron sits)
        let g = Guard {
            blocked: vec![vec![1.0, 0.0]],
            withdrawals: Vec::new(),
        };
        let c = [1000.0, 1000.0];
        assert!(g.blocks(1.0, &c, &[1000.0 + 5e-7, 1000.001]));
        assert!(!g.blocks(1.0, &[0.0, 0.0], &[5e-7, 1000.0]));
    }

    #[test]
    fn ties_for_the_home_go_to_the_first_neighbour() {
        // the plant on the centre of the silent 4: 3, 5, 1 and 7 are all one spacing away
        let (l, f) = space(&[4]);
        let mut first = None;
        l.for_each_neighbour(4, &mut |j| {
            first.get_or_insert(j);
        });
        assert_eq!(home(&l, &f, &[1.5, 1.5]), first);
    }

    #[test]
    fn descent_flows_and_steps_follow_each_axis_spacing() {
        // spacings 0.5 and 2; from neuron 4 at (0.75, 3): east falls by 1 (flow 2), north by 2
        // (flow 1), the corner 8 lowest
        let (l, f) = uneven(&[]);
        let s = sigma_of(&l, &f, &[9.0, 8.0, 7.0, 8.0, 6.0, 5.0, 7.0, 4.0, 0.0]);
        let mut out = InterneuronOutputs::default();
        // 0.9 north of the centre is still inside 4's cell (half a spacing is 1 along y)
        let q = [0.75, 3.9];
        out.compute_descent(&l, &f, &s, &q, &[1.25, 5.0], f.slot(8).unwrap());
        // P = q + (2/2)·0.5 e_x + (1/2)·2 e_y, wherever q is in the cell
        assert_planned(&out, [0.5, 1.0]);
        let q = [0.75, 3.5];
        out.compute_descent(&l, &f, &s, &q, &[1.25, 5.0], f.slot(8).unwrap());
        assert_planned(&out, [0.5, 1.0]);
        // each unit's flow is the displacement over its connection's length
        let flows: Vec<(u32, f64)> = out.units.iter().map(|u| (u.to, u.flow)).collect();
        assert_eq!(flows.len(), 2);
        assert!(flows[0].0 == 5 && close(flows[0].1, 0.5 / 0.5), "{flows:?}");
        assert!(flows[1].0 == 7 && close(flows[1].1, 1.0 / 2.0), "{flows:?}");
    }

    #[test]
    fn descent_from_a_face_of_the_home_cell_is_the_descent_from_inside() {
        let (l, f) = space(&[]);
        let s = sigma_of(&l, &f, &FALLING);
        let mut out = InterneuronOutputs::default();
        // (1, 1.5) lies on the face between 3 and 4 and belongs to 4
        assert_eq!(l.nearest(&[1.0, 1.5]), 4);
        out.compute_descent(&l, &f, &s, &[1.0, 1.5], &[2.5, 2.5], f.slot(8).unwrap());
        // steered along the flow-weighted gradient, not at 4's centre
        assert_planned(&out, [1.0, 0.5]);
    }

    #[test]
    fn descent_steps_towards_lower_coordinates_with_the_right_signs() {
        // west (3) falls by 2, south (1) by 1, the south-west corner (0) lowest; everything on
        // the other sides is higher than the home neuron 4
        let (_, _, _, out) = descend(
            &[],
            &[0.0, 5.0, 20.0, 4.0, 6.0, 20.0, 20.0, 20.0, 20.0],
            &[1.5, 1.5],
            &[0.5, 0.5],
            0,
        );
        assert!(!out.stalled);
        assert_planned(&out, [-1.0, -0.5]);
    }

    #[test]
    fn each_axis_offers_its_steeper_downhill_side_ties_to_the_lower_side() {
        let (l, f) = space(&[]);
        let mut out = InterneuronOutputs::default();
        let sink = f.slot(0).unwrap();
        // along x both sides fall; along y both rise
        for (west, east, want) in [(3.0, 5.0, -1.0), (5.0, 3.0, 1.0), (4.0, 4.0, -1.0)] {
            let s = sigma_of(&l, &f, &[0.0, 9.0, 9.0, west, 6.0, east, 9.0, 9.0, 9.0]);
            out.compute_descent(&l, &f, &s, &[1.5, 1.5], &[0.5, 0.5], sink);
            assert_eq!(out.planned, vec![want, 0.0], "west {west}, east {east}");
        }
    }

    #[test]
    fn normalising_a_flat_field_reads_no_flow() {
        let (l, f) = space(&[]);
        let s = vec![1.0; f.len()];
        let guard = Guard::default();
        let settings = read_settings(&guard, true);
        let b = blob_of(&f, &[(4, 1.0)]);
        let mut out = InterneuronOutputs::default();
        out.compute_guarded(&l, &f, &s, &b, &settings);
        assert_eq!(out.units.len(), 4);
        assert!(out.units.iter().all(|u| u.flow == 0.0));
        assert_eq!(out.planned, vec![0.0, 0.0]);
    }

    /// A 3ⁿ lattice over [0, 3]ⁿ, all active, with σ = 10 at the centre, falling by `fall[a]`
    /// for a step up along axis a and rising by 1 for a step down, except at the cells of
    /// `high` (offsets from the centre), which are above the centre.
    fn cube(fall: &[f64], high: &[Vec<i32>]) -> (Lattice, FreeSpace, Vec<f64>, usize) {
        let n = fall.len();
        let l = Lattice::new(&vec![0.0; n], &vec![3.0; n], &vec![3; n], false).unwrap();
        let f = FreeSpace::new(&l, &vec![true; l.len()]).unwrap();
        let mut s = vec![0.0; f.len()];
        let mut c = vec![0.0; n];
        for (a, x) in s.iter_mut().enumerate() {
            l.centre(f.neuron(a), &mut c);
            let o: Vec<i32> = c.iter().map(|x| (x - 1.5).round() as i32).collect();
            *x = 10.0;
            for k in 0..n {
                *x += match o[k] {
                    1 => -fall[k],
                    -1 => 1.0,
                    _ => 0.0,
                };
            }
            if high.contains(&o) {
                *x = 20.0;
            }
        }
        let centre = l.nearest(&vec![1.5; n]);
        (l, f, s, centre)
    }

    #[test]
    fn an_axis_joins_only_if_every_cell_of_the_box_it_spans_with_the_joined_ones_is_lower() {
        // 3-D: x (fall 5) and y (4) join; z (3) would span the cell x0 y+ z+, which is high
        let (l, f, s, centre) = cube(&[5.0, 4.0, 3.0], &[vec![0, 1, 1]]);
        let q = l.centre_vec(centre);
        let sink = f.slot(l.nearest(&[2.5, 2.5, 2.5])).unwrap();
        let mut out = InterneuronOutputs::default();
        out.compute_descent(&l, &f, &s, &q, &[2.5; 3], sink);
        assert_planned(&out, [1.0, 0.8]);
        assert!(close(out.planned[2], 0.0), "{:?}", out.planned);
        // 4-D: the fourth axis would span the cell with only the first and itself stepped
        let (l, f, s, centre) = cube(&[5.0, 4.0, 3.0, 2.0], &[vec![1, 0, 0, 1]]);
        let q = l.centre_vec(centre);
        let sink = f.slot(l.nearest(&[2.5; 4])).unwrap();
        out.compute_descent(&l, &f, &s, &q, &[2.5; 4], sink);
        let want = [1.0, 0.8, 0.6, 0.0];
        for k in 0..4 {
            assert!(close(out.planned[k], want[k]), "{:?}", out.planned);
        }
    }

    #[test]
    fn axis_connections_judge_alignment_relative_to_the_spacing() {
        // the neighbour 1000 away along x is off the axis by 5e-8, far below 1e-9 of the spacing
        let d = crate::model::grid::GraphDiscretization::new(
            2,
            vec![0.0, 0.0, 1000.0, 5e-8],
            vec![vec![1], vec![0]],
            &[-500.0, -500.0],
            &[1500.0, 500.0],
            &[1000.0, 1000.0],
        )
        .unwrap();
        let axes = axis_connections(&d, 0);
        assert_eq!(axes[0][1].map(|(j, _)| j), Some(1));
        assert!(axes[1].iter().all(|c| c.is_none()));
    }

    #[test]
    fn a_lower_whole_cell_is_an_active_neuron_centred_on_the_point_inside_the_box_and_lower() {
        // neurons on the box's faces and one outside it, spacing 100
        let d = crate::model::grid::GraphDiscretization::new(
            2,
            vec![0.0, 0.0, 200.0, 0.0, 300.0, 0.0, 100.0, 100.0],
            vec![vec![1, 3], vec![0, 2], vec![1], vec![0]],
            &[0.0, 0.0],
            &[200.0, 100.0],
            &[100.0, 100.0],
        )
        .unwrap();
        let f = FreeSpace::new(&d, &[true; 4]).unwrap();
        let s = [1.0, 1.0, 1.0, 5.0];
        let lower = |p: &[f64], than: f64| lower_whole_cell(&d, &f, &s, p, than);
        // on the lower and the upper face of the box: inside
        assert!(lower(&[0.0, 0.0], 2.0));
        assert!(lower(&[200.0, 0.0], 2.0));
        assert!(lower(&[100.0, 100.0], 6.0));
        // a neuron outside the box along one axis only: not a cell of the box
        assert!(!lower(&[300.0, 0.0], 2.0));
        // off a centre by 1e-7 of the spacing: the centre; by 1e-5: not a centre
        assert!(lower(&[1e-5, 0.0], 2.0));
        assert!(!lower(&[1e-3, 0.0], 2.0));
        // not lower: equal, or higher
        assert!(!lower(&[0.0, 0.0], 1.0));
        assert!(!lower(&[100.0, 100.0], 5.0));
        // a silent neuron is not a lower cell
        let silent = FreeSpace::new(&d, &[false, true, true, true]).unwrap();
        let s = [1.0, 1.0, 5.0];
        assert!(!lower_whole_cell(&d, &silent, &s, &[0.0, 0.0], 9.0));
    }
}
