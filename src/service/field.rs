//! `GetField`: the equilibrium for a state and target, and the planned velocities at sample
//! points (the paper's Fig. 4), through the same discretizing, interneuron and control units the
//! session's layers run. CPU-heavy: callers run it off the async workers.

use super::error::ServiceError;
use super::session::{Session, World};
use crate::model::closed_loop::{tracked_control, ControllerConfig};
use crate::model::discretizing::{Cancelled, DiscretizingLayer, LayerSettings};
use crate::model::field::full_field;
use crate::model::field::EquilibriumMap;
use crate::model::grid::Discretization;
use crate::model::interneuron::{InterneuronOutputs, ReadSettings, Reading};
use std::sync::Arc;

/// The equilibrium and planned speeds of one state and target.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldPicture {
    /// The equilibrium.
    pub map: EquilibriumMap,
    /// Sample points, flattened k × n (cell centres of a `k^n` grid, axis 0 fastest).
    pub points: Vec<f64>,
    /// Planned velocity at each sample point, flattened k × n; NaN where the point lies in an
    /// obstacle or has no path to the target.
    pub velocities: Vec<f64>,
}

/// The field of `session` in `world` for `state` and `target`, with planned velocities at the
/// cell centres of a `k^n` grid of sample points (none for `k = 0`). `stop` is asked before the
/// relaxation, inside it and before every sample point: true ends the work with
/// [`ServiceError::Cancelled`].
pub fn compute(
    session: &Session,
    world: &World,
    state: &[f64],
    target: &[f64],
    k: usize,
    stop: Cancelled,
) -> Result<FieldPicture, ServiceError> {
    let cancelled = || ServiceError::Cancelled("GetField".into());
    if stop() {
        return Err(cancelled());
    }
    let disc: Arc<dyn Discretization> = session.net.disc.clone();
    let n = disc.dim();
    let defaults = ControllerConfig::default();
    let mut layer = DiscretizingLayer::new(
        disc.clone(),
        world.space.clone(),
        world.obstacles.clone(),
        LayerSettings {
            coder: session.net.coder,
            field: session.field,
            wall_guard: session.preset.wall_guard(),
            relax: session.net.relax,
            solver: session.net.solver.clone(),
        },
        Some(&world.prepared),
    )?;
    layer.set_cancelled(stop.clone());
    layer.tick(state, target)?;
    let activity = full_field(&world.space, layer.sigma());
    let active = activity.iter().map(|a| !a.is_nan()).collect();
    let samples = if k == 0 { 0 } else { k.pow(n as u32) };
    let mut points = Vec::with_capacity(samples * n);
    let mut velocities = Vec::with_capacity(samples * n);
    let mut p = vec![0.0; n];
    let mut inter = InterneuronOutputs::default();
    let commands = session.commands.current();
    let (lo, up) = (disc.lower(), disc.upper());
    for s in 0..samples {
        if stop() {
            return Err(cancelled());
        }
        let mut rest = s;
        for a in 0..n {
            let i = rest % k;
            rest /= k;
            p[a] = lo[a] + (i as f64 + 0.5) * (up[a] - lo[a]) / k as f64;
        }
        points.extend_from_slice(&p);
        let Ok(coded) = layer.tick(&p, target) else {
            velocities.extend(std::iter::repeat_n(f64::NAN, n));
            continue;
        };
        inter.read(
            &Reading {
                disc: disc.as_ref(),
                space: layer.free_space(),
                sigma: layer.sigma(),
                blob: layer.blob(),
                state: &p,
                target,
                sink: layer.sink(),
            },
            &ReadSettings {
                rectification: defaults.rectification,
                normalise: defaults.normalise_flows,
                guard: &coded.guard,
            },
        );
        // the planned velocity as the control layer makes it (tracked speed, the guard's
        // withdrawal), which does not depend on the command connections
        let v = session
            .speed
            .tracked(coded.distance, inter.reach, session.tolerance);
        let tracked = tracked_control(disc.as_ref(), &inter, commands.as_ref(), v);
        velocities.extend(tracked.planned_velocity);
    }
    Ok(FieldPicture {
        map: EquilibriumMap {
            cells: session.net.disc.cells().iter().map(|&c| c as u32).collect(),
            activity,
            active,
        },
        points,
        velocities,
    })
}
