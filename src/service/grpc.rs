//! The `neuropilot.v1.Controller` gRPC service on top of the session registry.

use super::actors::TickReply;
use super::proto;
use super::proto::controller_server::Controller;
use super::session::{Registry, Session, StreamGuard, World};
use super::spec;
use super::status::ServiceError;
use crate::model::closed_loop::{
    dist, segment_hits, tracked_control, ControllerConfig, LoopMonitor,
};
use crate::model::discretizing::{DiscretizingLayer, LayerSettings};
use crate::model::error::check_vector;
use crate::model::field::full_field;
use crate::model::grid::Discretization;
use crate::model::interneuron::{InterneuronOutputs, ReadSettings, Reading};
use crate::model::learning::command_error;
use crate::model::plant::rk4_step;
use std::sync::Arc;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

/// The gRPC service: a thin layer that checks requests and talks to sessions.
#[derive(Clone)]
pub struct ControllerService {
    registry: Arc<Registry>,
}

impl ControllerService {
    /// The service over `registry`.
    pub fn new(registry: Arc<Registry>) -> Self {
        ControllerService { registry }
    }

    /// The registry.
    pub fn registry(&self) -> &Arc<Registry> {
        &self.registry
    }

    /// A session-closed error becomes "shutting down" when the whole server is stopping.
    fn finish(&self, e: ServiceError) -> Status {
        match e {
            ServiceError::SessionClosed(_) if self.registry.shutdown.is_cancelled() => {
                ServiceError::ShuttingDown.into()
            }
            e => e.into(),
        }
    }
}

/// The wire form of a tick's answer.
pub fn reply_to_proto(r: TickReply) -> proto::ControlReply {
    proto::ControlReply {
        seq: r.seq,
        control: r.control,
        planned_velocity: r.planned_velocity,
        distance_to_target: r.distance,
        reached: r.reached,
        stalled: r.stalled,
        timings: Some(proto::LayerTimings {
            discretizing_ns: r.timings_ns[0],
            interneuron_ns: r.timings_ns[1],
            control_ns: r.timings_ns[2],
        }),
        solve: Some(proto::SolveStats {
            solver: r.solve.solver.to_string(),
            iterations: r.solve.iterations.min(u32::MAX as usize) as u32,
            residual: r.solve.residual,
        }),
    }
}

type Reply<T> = Result<Response<T>, Status>;

/// Sends one item towards the client, waiting while the client reads slowly but not past the
/// session's closing (or shutdown). `Ok(false)` = the client went away.
async fn send_or_cancel<T>(
    tx: &mpsc::Sender<Result<T, Status>>,
    item: T,
    session: &Session,
) -> Result<bool, ServiceError> {
    tokio::select! {
        r = tx.send(Ok(item)) => Ok(r.is_ok()),
        _ = session.cancel.cancelled() => Err(ServiceError::SessionClosed(session.id.clone())),
    }
}

impl ControllerService {
    async fn run_stream(
        &self,
        mut inbound: Streaming<proto::ControlRequest>,
        tx: &mpsc::Sender<Result<proto::ControlReply, Status>>,
    ) -> Result<(), ServiceError> {
        let shutdown = self.registry.shutdown.clone();
        let first = tokio::select! {
            m = inbound.message() => m,
            _ = shutdown.cancelled() => return Err(ServiceError::ShuttingDown),
            _ = tx.closed() => return Ok(()),
        };
        let Ok(Some(mut msg)) = first else {
            return Ok(()); // the client went away or sent nothing
        };
        let session = self.registry.get(&msg.session_id)?;
        if msg.target.is_empty() {
            return Err(ServiceError::invalid(
                "the first ControlRequest of a stream must carry the target",
            ));
        }
        let _guard: StreamGuard =
            session.start_stream(self.registry.config.limits.max_streams_per_session)?;
        let mut target = Vec::new();
        // (state, control, time) of the previous timed request: with the next one, a movement
        let mut prev: Option<(Vec<f64>, Vec<f64>, f64)> = None;
        // progress along the free-space path, for the replies' `stalled`
        let h_min = session
            .disc
            .spacing()
            .iter()
            .cloned()
            .fold(f64::INFINITY, f64::min);
        let window = self.registry.config.defaults.stall_window;
        let mut monitor = LoopMonitor::new(window, 0.01 * h_min);
        let mut last_state: Option<Vec<f64>> = None;
        tracing::info!(session = %session.id, "control stream started");
        loop {
            if !msg.session_id.is_empty() && msg.session_id != session.id {
                return Err(ServiceError::invalid(format!(
                    "this stream drives session {}, a request names {}",
                    session.id, msg.session_id
                )));
            }
            if !msg.target.is_empty() {
                if msg.target != target {
                    monitor = LoopMonitor::new(window, 0.01 * h_min);
                }
                target = std::mem::take(&mut msg.target);
            }
            let span = tracing::trace_span!(
                parent: &session.span,
                "grpc",
                session = %session.id,
                seq = msg.seq,
                rpc = "StreamControl"
            );
            let state = std::mem::take(&mut msg.state);
            if let (Some((before, control, t0)), Some(t1)) = (&prev, msg.time) {
                session.observe_movement(before, control, &state, t1 - t0);
            }
            let keep = (session.adapts() && msg.time.is_some()).then(|| state.clone());
            let here = state.clone();
            let tick = session
                .tick(msg.seq, state, target.clone())
                .instrument(span);
            let mut reply = tokio::select! {
                r = tick => r?,
                _ = tx.closed() => return Ok(()),
            };
            let from = last_state.as_deref().unwrap_or(&here);
            if !reply.reached && monitor.observe(from, &here, reply.distance_to_go).is_some() {
                reply.stalled = true;
            }
            last_state = Some(here);
            session.touch();
            prev = match (keep, msg.time) {
                (Some(q), Some(t)) => Some((q, reply.control.clone(), t)),
                _ => None,
            };
            if !send_or_cancel(tx, reply_to_proto(reply), &session).await? {
                return Ok(()); // the client went away
            }
            let next = tokio::select! {
                m = inbound.message() => m,
                _ = session.cancel.cancelled() => return Err(ServiceError::SessionClosed(session.id.clone())),
                _ = tx.closed() => return Ok(()),
            };
            match next {
                Ok(Some(m)) => msg = m,
                Ok(None) => return Ok(()),
                Err(status) => {
                    tracing::debug!(session = %session.id, %status, "control stream broken by the client");
                    return Ok(());
                }
            }
        }
    }

    async fn run_drive(
        &self,
        session: Arc<Session>,
        req: proto::DriveRequest,
        max_steps: u32,
        tx: &mpsc::Sender<Result<proto::DriveStep, Status>>,
    ) -> Result<(), ServiceError> {
        let disc = session.disc.clone();
        let h_min = disc.spacing().iter().cloned().fold(f64::INFINITY, f64::min);
        let dt = if req.dt > 0.0 {
            req.dt
        } else {
            0.25 * h_min / session.speed.speed
        };
        let mut monitor =
            LoopMonitor::new(self.registry.config.defaults.stall_window, 0.01 * h_min);
        let target = req.target;
        let mut q = req.start;
        let mut next = vec![0.0; q.len()];
        let mut t = 0.0;
        for step in 0..max_steps as u64 {
            let span = tracing::trace_span!(
                parent: &session.span,
                "grpc",
                session = %session.id,
                seq = step,
                rpc = "Drive"
            );
            let tick = session
                .tick(step, q.clone(), target.clone())
                .instrument(span);
            let reply = tokio::select! {
                r = tick => r?,
                _ = tx.closed() => return Ok(()),
            };
            session.touch();
            let reached = reply.reached;
            let stalled = reply.stalled;
            let to_go = reply.distance_to_go;
            let control = reply.control.clone();
            let out = proto::DriveStep {
                step,
                time: t,
                state: q.clone(),
                reply: Some(reply_to_proto(reply)),
                shm_round_trip_ns: 0,
                shm_published_ns: 0,
            };
            if !send_or_cancel(tx, out, &session).await? {
                return Ok(());
            }
            if reached {
                return Ok(());
            }
            if stalled {
                return Err(ServiceError::DriveAborted(format!(
                    "stalled after {step} steps, {:.4} from the target: no lower neuron on the way",
                    dist(&q, &target)
                )));
            }
            rk4_step(session.plant.as_ref(), &q, &control, dt, &mut next);
            session.observe_movement(&q, &control, &next, dt);
            t += dt;
            let world = session.world();
            if disc.check_point("state", &next).is_err()
                || segment_hits(&world.obstacles, &q, &next)
            {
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
            "{max_steps} steps were not enough; {:.4} from the target",
            dist(&q, &target)
        )))
    }
}

impl ControllerService {
    fn max_steps(&self, asked: u32) -> Result<u32, ServiceError> {
        let max_steps = if asked == 0 {
            self.registry.config.defaults.drive_max_steps
        } else {
            asked
        };
        let limit = self.registry.config.limits.max_drive_steps;
        if max_steps > limit {
            return Err(ServiceError::Limit(format!(
                "max_steps = {max_steps} is above this server's limit of {limit}"
            )));
        }
        Ok(max_steps)
    }

    async fn drive_shm(
        &self,
        session: Arc<Session>,
        req: proto::DriveRequest,
    ) -> Reply<ReceiverStream<Result<proto::DriveStep, Status>>> {
        let n = session.disc.dim();
        check_vector("target", &req.target, n).map_err(ServiceError::from)?;
        session
            .world()
            .check_point(&session.disc, "target", &req.target)
            .map_err(ServiceError::from)?;
        crate::shm::wire::validate_name(&req.shm_plant).map_err(ServiceError::from)?;
        let max_steps = self.max_steps(req.max_steps)?;
        let guard = session.start_stream(self.registry.config.limits.max_streams_per_session)?;
        let (tx, rx) = mpsc::channel(self.registry.config.runtime.channel_capacity);
        let this = self.clone();
        tokio::spawn(async move {
            let _guard = guard;
            tracing::info!(session = %session.id, plant = %req.shm_plant, max_steps, "shared-memory drive started");
            let r = super::bridge::drive_shm(
                session,
                req.shm_plant,
                req.target,
                max_steps,
                this.registry.config.defaults.stall_window,
                this.registry.config.runtime.bridge(),
                &tx,
            )
            .await;
            if let Err(e) = r {
                tracing::info!(error = %e, "shared-memory drive ended with an error");
                let _ = tx.send(Err(this.finish(e))).await;
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

/// The equilibrium for `state`/`target` and planned velocities at sample points (blocking),
/// through the same discretizing, interneuron and control units the session's layers run.
pub(crate) fn compute_field(
    session: &Session,
    world: &World,
    state: &[f64],
    target: &[f64],
    k: usize,
) -> Result<proto::Field, ServiceError> {
    let disc: Arc<dyn Discretization> = session.disc.clone();
    let n = disc.dim();
    let defaults = ControllerConfig::default();
    let mut layer = DiscretizingLayer::new(
        disc.clone(),
        world.space.clone(),
        world.obstacles.clone(),
        LayerSettings {
            coder: session.coder,
            field: session.field,
            wall_guard: defaults.wall_guard,
            relax: session.relax,
            solver: session.solver.clone(),
        },
        None,
    )?;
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
    Ok(proto::Field {
        cells: session.disc.cells().iter().map(|&c| c as u32).collect(),
        activity,
        active,
        points,
        velocities,
        centres: Vec::new(),
    })
}

#[tonic::async_trait]
impl Controller for ControllerService {
    async fn create_session(
        &self,
        request: Request<proto::CreateSessionRequest>,
    ) -> Reply<proto::SessionInfo> {
        let s = self.registry.create(request.into_inner()).await?;
        Ok(Response::new(s.info()))
    }

    async fn get_session(&self, request: Request<proto::SessionRef>) -> Reply<proto::SessionInfo> {
        let s = self.registry.get(&request.into_inner().session_id)?;
        let mut info = s.info();
        let err = tokio::task::spawn_blocking(move || {
            let w = s.world();
            command_error(
                s.disc.as_ref(),
                &w.space,
                s.plant.as_ref(),
                s.commands.current().as_ref(),
            )
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("measuring the commands: {e}")))?;
        info.command_error = Some(err.mean);
        Ok(Response::new(info))
    }

    async fn list_sessions(
        &self,
        _request: Request<proto::ListSessionsRequest>,
    ) -> Reply<proto::ListSessionsResponse> {
        let sessions = self.registry.list().iter().map(|s| s.info()).collect();
        Ok(Response::new(proto::ListSessionsResponse { sessions }))
    }

    async fn close_session(
        &self,
        request: Request<proto::SessionRef>,
    ) -> Reply<proto::SessionInfo> {
        let s = self
            .registry
            .close(&request.into_inner().session_id, "closed by a client")?;
        Ok(Response::new(s.info()))
    }

    async fn update_world(
        &self,
        request: Request<proto::UpdateWorldRequest>,
    ) -> Reply<proto::SessionInfo> {
        let req = request.into_inner();
        let session = self.registry.get(&req.session_id)?;
        let world = req
            .world
            .ok_or_else(|| ServiceError::invalid("world is required"))?;
        let disc = session.disc.clone();
        let same = |a: &[f64], b: &[f64]| a.is_empty() || a == b;
        let cells: Vec<usize> = world.cells.iter().map(|&c| c as usize).collect();
        if !same(&world.lower, disc.lower())
            || !same(&world.upper, disc.upper())
            || !(cells.is_empty() || cells == disc.cells())
        {
            return Err(ServiceError::invalid(format!(
                "UpdateWorld keeps the lattice: lower/upper/cells must be empty or {:?}/{:?}/{:?}",
                disc.lower(),
                disc.upper(),
                disc.cells()
            ))
            .into());
        }
        let obstacles = spec::obstacles(&world, disc.as_ref())?;
        let shape = spec::grid_shape_of(&obstacles);
        if let (Some(new), Some(old)) = (&shape, &session.grid_shape) {
            if new != old {
                return Err(ServiceError::invalid(format!(
                    "world.occupancy.shape {new:?}: UpdateWorld takes a grid of the session's shape {old:?}"
                ))
                .into());
            }
        }
        // the session's clearance unless the update sets one
        let clearance = match world.clearance {
            Some(_) => spec::clearance(&world)?,
            None => session.clearance,
        };
        let new = tokio::task::spawn_blocking(move || World::build(&disc, obstacles, clearance))
            .await
            .map_err(|e| ServiceError::Internal(format!("building the free space: {e}")))?
            .map_err(ServiceError::from)?;
        session.set_world(new).await.map_err(|e| self.finish(e))?;
        tracing::info!(session = %session.id, active = session.world().space.len(), "world updated");
        Ok(Response::new(session.info()))
    }

    type StreamControlStream = ReceiverStream<Result<proto::ControlReply, Status>>;

    async fn stream_control(
        &self,
        request: Request<Streaming<proto::ControlRequest>>,
    ) -> Reply<Self::StreamControlStream> {
        let inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(self.registry.config.runtime.channel_capacity);
        let this = self.clone();
        tokio::spawn(async move {
            match this.run_stream(inbound, &tx).await {
                Ok(()) => tracing::info!("control stream ended"),
                Err(e) => {
                    tracing::info!(error = %e, "control stream ended with an error");
                    let _ = tx.send(Err(this.finish(e))).await;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type DriveStream = ReceiverStream<Result<proto::DriveStep, Status>>;

    async fn drive(&self, request: Request<proto::DriveRequest>) -> Reply<Self::DriveStream> {
        let req = request.into_inner();
        let session = self.registry.get(&req.session_id)?;
        let limits = &self.registry.config.limits;
        let n = session.disc.dim();
        if !req.shm_plant.is_empty() {
            return self.drive_shm(session, req).await;
        }
        check_vector("start", &req.start, n).map_err(ServiceError::from)?;
        check_vector("target", &req.target, n).map_err(ServiceError::from)?;
        session
            .world()
            .check_pair(
                &session.disc,
                &session.coder,
                "start",
                &req.start,
                &req.target,
            )
            .map_err(ServiceError::from)?;
        if !(req.dt.is_finite() && req.dt >= 0.0) {
            return Err(ServiceError::invalid(format!(
                "dt = {} (0 = default, or positive)",
                req.dt
            ))
            .into());
        }
        let max_steps = if req.max_steps == 0 {
            self.registry.config.defaults.drive_max_steps
        } else {
            req.max_steps
        };
        if max_steps > limits.max_drive_steps {
            return Err(ServiceError::Limit(format!(
                "max_steps = {max_steps} is above this server's limit of {}",
                limits.max_drive_steps
            ))
            .into());
        }
        let guard = session.start_stream(limits.max_streams_per_session)?;
        let (tx, rx) = mpsc::channel(self.registry.config.runtime.channel_capacity);
        let this = self.clone();
        tokio::spawn(async move {
            let _guard = guard;
            tracing::info!(session = %session.id, max_steps, "drive started");
            if let Err(e) = this.run_drive(session, req, max_steps, &tx).await {
                tracing::debug!(error = %e, "drive ended with an error");
                let _ = tx.send(Err(this.finish(e))).await;
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type LearnStream = ReceiverStream<Result<proto::LearnProgress, Status>>;

    async fn learn(&self, request: Request<proto::LearnRequest>) -> Reply<Self::LearnStream> {
        let req = request.into_inner();
        let session = self.registry.get(&req.session_id)?;
        let plan = super::learning::plan(&req)?;
        if plan.save_as.is_some() && !self.registry.weights.can_publish() {
            return Err(ServiceError::NoWeights(
                "save_as needs a weights directory: start the server with `neuropilot serve --weights DIR`"
                    .into(),
            )
            .into());
        }
        let guard = session.start_stream(self.registry.config.limits.max_streams_per_session)?;
        let (tx, rx) = mpsc::channel(self.registry.config.runtime.channel_capacity);
        let this = self.clone();
        tokio::spawn(async move {
            let _guard = guard;
            let r = super::learning::run(this.registry.clone(), session, plan, &tx).await;
            if let Err(e) = r {
                tracing::info!(error = %e, "learning ended with an error");
                let _ = tx.send(Err(this.finish(e))).await;
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn get_field(&self, request: Request<proto::FieldRequest>) -> Reply<proto::Field> {
        let req = request.into_inner();
        let session = self.registry.get(&req.session_id)?;
        let world = session.world();
        world
            .check_pair(
                &session.disc,
                &session.coder,
                "state",
                &req.state,
                &req.target,
            )
            .map_err(ServiceError::from)?;
        let k = req.samples_per_axis as usize;
        let samples = (k as u64).saturating_pow(session.disc.dim() as u32);
        let max = self.registry.config.limits.max_field_samples as u64;
        if k > 0 && samples > max {
            return Err(ServiceError::Limit(format!(
                "samples_per_axis = {k} is {samples} sample points; this server allows {max}"
            ))
            .into());
        }
        let field = tokio::task::spawn_blocking(move || {
            compute_field(&session, &world, &req.state, &req.target, k)
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("computing the field: {e}")))??;
        Ok(Response::new(field))
    }
}
