//! `Drive` with the session's plant model: the server integrates the plant (RK4) and the loop
//! runs through the session's layers, step by step, until the target is reached, the plant
//! stalls or collides, or the steps run out.

use super::error::ServiceError;
use super::session::Session;
use crate::layers::TickReply;
use crate::model::closed_loop::{dist, segment_hits, LoopMonitor};
use crate::model::error::check_vector;
use crate::model::grid::Discretization;
use crate::model::plant::rk4_step;
use std::future::Future;
use std::sync::Arc;
use tracing::Instrument;

/// One step of a drive: the state at `time` and the controller's answer to it.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveStep {
    /// Step number.
    pub step: u64,
    /// Time of the state (seconds).
    pub time: f64,
    /// The state.
    pub state: Vec<f64>,
    /// The controller's answer.
    pub reply: TickReply,
    /// Shared-memory drives: the plant's round trip of the previous step (ns); 0 otherwise.
    pub shm_round_trip_ns: u64,
    /// Shared-memory drives: when the plant published this state (its clock, ns); 0 otherwise.
    pub shm_published_ns: u64,
}

/// A checked drive request.
#[derive(Debug, Clone, PartialEq)]
pub struct DrivePlan {
    /// Start state.
    pub start: Vec<f64>,
    /// Target.
    pub target: Vec<f64>,
    /// Integration step (seconds).
    pub dt: f64,
    /// Step budget.
    pub max_steps: u32,
    /// Steps without progress before the run counts as stalled.
    pub stall_window: usize,
}

impl DrivePlan {
    /// Checks start, target (dimension, finite, free, connected) and `dt` (0 = a quarter of the
    /// smallest spacing at cruise speed) against `session`.
    pub fn new(
        session: &Session,
        start: Vec<f64>,
        target: Vec<f64>,
        dt: f64,
        max_steps: u32,
        stall_window: usize,
    ) -> Result<Self, ServiceError> {
        let n = session.net.disc.dim();
        check_vector("start", &start, n)?;
        check_vector("target", &target, n)?;
        session.world().check_pair(
            &session.net.disc,
            &session.net.coder,
            session.field,
            "start",
            &start,
            &target,
        )?;
        if !(dt.is_finite() && dt >= 0.0) {
            return Err(ServiceError::invalid(format!(
                "dt = {dt} (0 = default, or positive)"
            )));
        }
        let h_min = session.h_min();
        let dt = if dt > 0.0 {
            dt
        } else {
            0.25 * h_min / session.speed.speed
        };
        Ok(DrivePlan {
            start,
            target,
            dt,
            max_steps,
            stall_window,
        })
    }
}

/// Runs `plan` on `session`, handing every step to `emit` (which returns false when nobody
/// listens any more: the run ends quietly). Ends with `Ok` when the target is reached or the
/// listener left, [`ServiceError::DriveAborted`] on a stall or collision,
/// [`ServiceError::OutOfSteps`] when the budget runs out.
pub async fn run<F, Fut>(
    session: Arc<Session>,
    plan: DrivePlan,
    mut emit: F,
) -> Result<(), ServiceError>
where
    F: FnMut(DriveStep) -> Fut,
    Fut: Future<Output = Result<bool, ServiceError>>,
{
    let disc = session.net.disc.clone();
    let h_min = session.h_min();
    let mut monitor = LoopMonitor::new(plan.stall_window, 0.01 * h_min);
    let target = plan.target;
    let mut q = plan.start;
    let mut next = vec![0.0; q.len()];
    let mut t = 0.0;
    for step in 0..plan.max_steps as u64 {
        let span = tracing::trace_span!(
            parent: &session.span,
            "grpc",
            session = %session.id,
            seq = step,
            rpc = "Drive"
        );
        let reply = session
            .tick(step, q.clone(), target.clone())
            .instrument(span)
            .await?;
        session.touch();
        let (reached, stalled, to_go) = (reply.reached, reply.stalled, reply.distance_to_go);
        let control = reply.control.clone();
        let out = DriveStep {
            step,
            time: t,
            state: q.clone(),
            reply,
            shm_round_trip_ns: 0,
            shm_published_ns: 0,
        };
        if !emit(out).await? || reached {
            return Ok(());
        }
        if stalled {
            return Err(ServiceError::DriveAborted(format!(
                "stalled after {step} steps, {:.4} from the target: no lower neuron on the way",
                dist(&q, &target)
            )));
        }
        rk4_step(session.net.plant.as_ref(), &q, &control, plan.dt, &mut next);
        session.observe_movement(&q, &control, &next, plan.dt);
        t += plan.dt;
        let world = session.world();
        if disc.check_point("state", &next).is_err() || segment_hits(&world.obstacles, &q, &next) {
            return Err(ServiceError::DriveAborted(format!(
                "collision: after step {step} the plant at {next:?} left free space"
            )));
        }
        if let Some(verdict) = monitor.observe(&q, &next, to_go) {
            return Err(ServiceError::DriveAborted(format!(
                "{verdict:?} after {} steps, {:.4} from the target",
                step + 1,
                dist(&next, &target)
            )));
        }
        std::mem::swap(&mut q, &mut next);
    }
    Err(ServiceError::OutOfSteps(format!(
        "{} steps were not enough; {:.4} from the target",
        plan.max_steps,
        dist(&q, &target)
    )))
}
