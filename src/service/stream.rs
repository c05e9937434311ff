//! The closed loop of one `StreamControl` stream, as the service sees it: the stream's current
//! target, the movements it observes for online adaptation (two consecutive timed states), and
//! the progress that decides whether a reply says `stalled`.

use super::error::ServiceError;
use super::session::Session;
use crate::layers::TickReply;
use crate::model::closed_loop::LoopMonitor;
use tracing::Instrument;

/// The state of one control stream on a session.
#[derive(Debug)]
pub struct ControlStream {
    target: Vec<f64>,
    /// (state, control, time) of the previous timed request: with the next one, a movement.
    prev: Option<(Vec<f64>, Vec<f64>, f64)>,
    window: usize,
    min_progress: f64,
    monitor: LoopMonitor,
    last_state: Option<Vec<f64>>,
}

impl ControlStream {
    /// A stream on `session` whose replies say `stalled` after `window` ticks without progress
    /// along the free-space path.
    pub fn new(session: &Session, window: usize) -> Self {
        let min_progress = 0.01 * session.h_min();
        ControlStream {
            target: Vec::new(),
            prev: None,
            window,
            min_progress,
            monitor: LoopMonitor::new(window, min_progress),
            last_state: None,
        }
    }

    /// True until a target has been given.
    pub fn needs_target(&self) -> bool {
        self.target.is_empty()
    }

    /// One tick at `state`: `target` replaces the stream's target when not empty; `time` (the
    /// plant's clock) lets an adapting session learn from the movement since the previous timed
    /// state.
    pub async fn tick(
        &mut self,
        session: &Session,
        seq: u64,
        state: Vec<f64>,
        target: Vec<f64>,
        time: Option<f64>,
    ) -> Result<TickReply, ServiceError> {
        if !target.is_empty() {
            if target != self.target {
                self.monitor = LoopMonitor::new(self.window, self.min_progress);
            }
            self.target = target;
        }
        if let (Some((before, control, t0)), Some(t1)) = (&self.prev, time) {
            session.observe_movement(before, control, &state, t1 - t0);
        }
        let keep = (session.adapts() && time.is_some()).then(|| state.clone());
        let here = state.clone();
        let span = tracing::trace_span!(
            parent: &session.span,
            "grpc",
            session = %session.id,
            seq,
            rpc = "StreamControl"
        );
        let mut reply = session
            .tick(seq, state, self.target.clone())
            .instrument(span)
            .await?;
        session.touch();
        let from = self.last_state.as_deref().unwrap_or(&here);
        if !reply.reached
            && self
                .monitor
                .observe(from, &here, reply.distance_to_go)
                .is_some()
        {
            reply.stalled = true;
        }
        self.last_state = Some(here);
        self.prev = match (keep, time) {
            (Some(q), Some(t)) => Some((q, reply.control.clone(), t)),
            _ => None,
        };
        Ok(reply)
    }
}
