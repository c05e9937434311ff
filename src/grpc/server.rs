//! The `neuropilot.v1.Controller` gRPC service: a thin layer that turns requests into the
//! service's plans, runs them, and turns the results into messages.

use super::proto;
use super::proto::controller_server::Controller;
use super::spec;
use crate::layers::TickReply;
use crate::model::grid::Discretization;
use crate::model::learning::command_error;
use crate::service::drive::{DrivePlan, DriveStep};
use crate::service::learning::LearnReport;
use crate::service::session::Session;
use crate::service::stream::ControlStream;
use crate::service::{Registry, ServiceError};
use crate::telemetry::dashboard::{FieldFuture, FieldView, Observatory, SessionSummary};
use std::sync::Arc;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

/// The gRPC service over a registry of sessions.
#[derive(Clone)]
pub struct ControllerService {
    registry: Arc<Registry>,
    /// The spec each live world was built from, by world id (what `world_ref` stands for).
    world_specs: dashmap::DashMap<String, Arc<proto::WorldSpec>>,
}

impl ControllerService {
    /// The service over `registry`.
    pub fn new(registry: Arc<Registry>) -> Self {
        ControllerService {
            registry,
            world_specs: Default::default(),
        }
    }

    /// The spec of the live world `id` (`CreateSessionRequest.world_ref`).
    fn world_spec(&self, id: &str) -> Result<Arc<proto::WorldSpec>, ServiceError> {
        if self.registry.worlds.get(id).is_none() {
            self.world_specs.remove(id);
            return Err(ServiceError::WorldNotFound(id.to_string()));
        }
        self.world_specs
            .get(id)
            .map(|s| s.clone())
            .ok_or_else(|| ServiceError::WorldNotFound(id.to_string()))
    }

    /// Remembers the spec world `id` was built from, forgetting first the specs of worlds
    /// nobody holds any more: so the specs kept are never more than those of the worlds alive
    /// at the last new one (whose grids the memory limit counts).
    fn remember_world(&self, id: &str, spec: impl FnOnce() -> proto::WorldSpec) {
        if self.world_specs.contains_key(id) {
            return;
        }
        let worlds = &self.registry.worlds;
        self.world_specs.retain(|k, _| worlds.get(k).is_some());
        self.world_specs.insert(id.to_string(), Arc::new(spec()));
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

    /// A server-streaming reply fed by `work` on a task of its own (given this service and the
    /// stream's sender); when `work` fails, the stream ends with its status.
    fn spawn_stream<T, F, Fut>(&self, work: F) -> Response<ReceiverStream<Result<T, Status>>>
    where
        T: Send + 'static,
        F: FnOnce(Self, mpsc::Sender<Result<T, Status>>) -> Fut + Send + 'static,
        Fut: std::future::Future<Output = Result<(), ServiceError>> + Send + 'static,
    {
        let (tx, rx) = mpsc::channel(self.registry.config.runtime.channel_capacity);
        let this = self.clone();
        tokio::spawn(async move {
            if let Err(e) = work(this.clone(), tx.clone()).await {
                let _ = tx.send(Err(this.finish(e))).await;
            }
        });
        Response::new(ReceiverStream::new(rx))
    }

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
}

/// The wire form of a tick's answer; `draining` when the server is draining.
pub fn reply_to_proto(r: TickReply, draining: bool) -> proto::ControlReply {
    proto::ControlReply {
        draining,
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

/// The wire form of a drive step; `draining` when the server is draining.
pub fn step_to_proto(s: DriveStep, draining: bool) -> proto::DriveStep {
    proto::DriveStep {
        step: s.step,
        time: s.time,
        state: s.state,
        reply: Some(reply_to_proto(s.reply, draining)),
        shm_round_trip_ns: s.shm_round_trip_ns,
        shm_published_ns: s.shm_published_ns,
    }
}

/// The wire form of a learning report.
pub fn report_to_proto(r: &LearnReport) -> proto::LearnProgress {
    let p = &r.progress;
    let (saved_as, version) = r.saved.clone().unwrap_or_default();
    proto::LearnProgress {
        samples_done: p.samples_done,
        samples_total: p.samples_total,
        error_mean: p.command_error.map_or(f64::NAN, |e| e.mean),
        error_max: p.command_error.map_or(f64::NAN, |e| e.max),
        speed_field_deg: p.speed_field_deg.unwrap_or(f64::NAN),
        samples_per_second: p.samples_per_second,
        done: r.done,
        saved_as,
        version,
        save_error: r.save_error.clone().unwrap_or_default(),
        // before any movement every connection is untrained: 90 by the field's definition
        observed_error_deg: p.observed_error_deg.unwrap_or(90.0),
    }
}

/// A session's description.
pub fn session_info(s: &Session) -> proto::SessionInfo {
    let w = s.world();
    let (commands, commands_version) = s.commands_source();
    proto::SessionInfo {
        session_id: s.id.clone(),
        dimensions: s.net.disc.dim() as u32,
        controls: s.net.plant.controls() as u32,
        neurons: s.net.disc.len() as u64,
        active_neurons: w.space.len() as u64,
        interneurons: w.space.connections() as u64,
        solver: s.net.solver.clone(),
        tolerance: s.tolerance,
        speed: s.speed.speed,
        lower: s.net.disc.lower().to_vec(),
        upper: s.net.disc.upper().to_vec(),
        cells: s.net.disc.cells().iter().map(|&k| k as u32).collect(),
        active_streams: s.streams(),
        memory_bytes: s.memory_bytes(),
        world_id: w.id.to_string(),
        world_bytes: w.bytes(),
        fleet: s
            .fleet
            .as_ref()
            .map(|m| m.fleet().to_string())
            .unwrap_or_default(),
        radius: s.radius,
        plant: s.net.plant.describe(),
        field: s.field.name().into(),
        preset: s.preset.name().into(),
        commands,
        commands_version,
        adapted_movements: s.adapted_movements(),
        command_error: None,
        clearance: s
            .clearance
            .unwrap_or_else(|| 0.5 * s.net.disc.spacing().iter().cloned().fold(0.0, f64::max)),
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
        let _guard = session.start_stream(self.registry.config.limits.max_streams_per_session)?;
        let mut stream = ControlStream::new(&session, self.registry.config.defaults.stall_window);
        tracing::info!(session = %session.id, "control stream started");
        loop {
            if !msg.session_id.is_empty() && msg.session_id != session.id {
                return Err(ServiceError::invalid(format!(
                    "this stream drives session {}, a request names {}",
                    session.id, msg.session_id
                )));
            }
            let tick = stream.tick(
                &session,
                msg.seq,
                std::mem::take(&mut msg.state),
                std::mem::take(&mut msg.target),
                msg.time,
            );
            let reply = tokio::select! {
                r = tick => r?,
                _ = tx.closed() => return Ok(()),
            };
            let reply = reply_to_proto(reply, self.registry.draining.is_cancelled());
            if !send_or_cancel(tx, reply, &session).await? {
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

    async fn drive_shm(
        &self,
        session: Arc<Session>,
        req: proto::DriveRequest,
    ) -> Reply<ReceiverStream<Result<proto::DriveStep, Status>>> {
        let n = session.net.disc.dim();
        crate::model::error::check_vector("target", &req.target, n).map_err(ServiceError::from)?;
        session
            .world()
            .check_point(&session.net.disc, "target", &req.target)
            .map_err(ServiceError::from)?;
        spec::check_name_length("shm_plant", &req.shm_plant, &self.registry.config.limits)?;
        crate::shm::wire::validate_name(&req.shm_plant).map_err(ServiceError::from)?;
        // the plant process owns its state and its clock
        if !req.start.is_empty() || req.dt != 0.0 {
            return Err(ServiceError::invalid(
                "start and dt: a shared-memory Drive takes the plant's own state and clock; leave \
                 them empty and 0 (reposition the plant in the simulator)",
            )
            .into());
        }
        let max_steps = self.max_steps(req.max_steps)?;
        let guard = session.start_stream(self.registry.config.limits.max_streams_per_session)?;
        Ok(self.spawn_stream(move |this, tx| async move {
            let _guard = guard;
            tracing::info!(session = %session.id, plant = %req.shm_plant, max_steps, "shared-memory drive started");
            let out = tx.clone();
            crate::shm::attach::drive(
                session,
                req.shm_plant,
                req.target,
                max_steps,
                this.registry.config.defaults.stall_window,
                crate::shm::BridgeConfig::from_runtime(&this.registry.config.runtime),
                |batch: Vec<DriveStep>| {
                    let out = out.clone();
                    let draining = this.registry.draining.is_cancelled();
                    async move {
                        for s in batch {
                            if out.send(Ok(step_to_proto(s, draining))).await.is_err() {
                                return false;
                            }
                        }
                        true
                    }
                },
                tx.closed(),
            )
            .await
            .inspect_err(|e| tracing::info!(error = %e, "shared-memory drive ended with an error"))
        }))
    }
}

#[tonic::async_trait]
impl Controller for ControllerService {
    async fn create_session(
        &self,
        request: Request<proto::CreateSessionRequest>,
    ) -> Reply<proto::SessionInfo> {
        let mut req = request.into_inner();
        if !req.world_ref.is_empty() {
            if req.world.is_some() {
                return Err(ServiceError::invalid(
                    "world and world_ref: give one (world_ref stands for a live world's spec)",
                )
                .into());
            }
            req.world = Some((*self.world_spec(&req.world_ref)?).clone());
        }
        // what the request's sizes alone decide is refused here, at once
        spec::screen(&req, &self.registry.config)?;
        let world = req.world.clone();
        // checking can load a weights file: off the async workers too
        let registry = self.registry.clone();
        let plan = self
            .registry
            .compute(move || spec::plan(&req, registry.weights.as_ref(), &registry.config))
            .await??;
        let s = self.registry.create(plan).await?;
        if let Some(w) = world {
            self.remember_world(&s.world().id, || w);
        }
        Ok(Response::new(session_info(&s)))
    }

    async fn get_session(&self, request: Request<proto::SessionRef>) -> Reply<proto::SessionInfo> {
        let s = self.registry.get(&request.into_inner().session_id)?;
        let mut info = session_info(&s);
        let err = self
            .registry
            .compute(move || {
                let w = s.world();
                command_error(
                    s.net.disc.as_ref(),
                    &w.space,
                    s.net.plant.as_ref(),
                    s.commands.current().as_ref(),
                )
            })
            .await?;
        info.command_error = Some(err.mean);
        Ok(Response::new(info))
    }

    async fn list_sessions(
        &self,
        _request: Request<proto::ListSessionsRequest>,
    ) -> Reply<proto::ListSessionsResponse> {
        let sessions = self
            .registry
            .list()
            .iter()
            .map(|s| session_info(s))
            .collect();
        Ok(Response::new(proto::ListSessionsResponse { sessions }))
    }

    async fn close_session(
        &self,
        request: Request<proto::SessionRef>,
    ) -> Reply<proto::SessionInfo> {
        let s = self
            .registry
            .close(&request.into_inner().session_id, "closed by a client")?;
        Ok(Response::new(session_info(&s)))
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
        // the spec the new world stands for (`world_ref`): the old one's with the new obstacles
        let base = self
            .world_specs
            .get(&*session.world().id)
            .map(|s| s.clone());
        let respec = base.map(|b| proto::WorldSpec {
            obstacles: world.obstacles.clone(),
            occupancy: world.occupancy.clone(),
            clearance: world.clearance.or(b.clearance),
            ..(*b).clone()
        });
        let (s, limits) = (session.clone(), self.registry.config.limits.clone());
        // the new world's per-layout work is made here, counted against the limits, so that no
        // tick makes it inline; a client that goes away stops the build at its next check.
        // First the parsed obstacles (a grid's parsing and checks off the async workers); then the
        // session's new world: an equal one already built, or a build of its own (the world the
        // session leaves stays as it is for the sessions that share it)
        let parsed = self
            .registry
            .compute(move || spec::update(&world, &s, &limits))
            .await??;
        let (obstacles, clearance) = (Arc::new(parsed.0), parsed.1);
        let s = &session;
        let new = self
            .registry
            .world(
                &s.net.disc,
                &obstacles,
                clearance,
                s.field,
                &s.net.solver,
                s.net.relax,
            )
            .await?
            .world;
        if let Some(spec) = respec {
            self.remember_world(&new.id, || spec);
        }
        session.set_world(new).await.map_err(|e| self.finish(e))?;
        tracing::info!(session = %session.id, active = session.world().space.len(), "world updated");
        Ok(Response::new(session_info(&session)))
    }

    type StreamControlStream = ReceiverStream<Result<proto::ControlReply, Status>>;

    async fn stream_control(
        &self,
        request: Request<Streaming<proto::ControlRequest>>,
    ) -> Reply<Self::StreamControlStream> {
        let inbound = request.into_inner();
        Ok(self.spawn_stream(|this, tx| async move {
            let r = this.run_stream(inbound, &tx).await;
            match &r {
                Ok(()) => tracing::info!("control stream ended"),
                Err(e) => tracing::info!(error = %e, "control stream ended with an error"),
            }
            r
        }))
    }

    type DriveStream = ReceiverStream<Result<proto::DriveStep, Status>>;

    async fn drive(&self, request: Request<proto::DriveRequest>) -> Reply<Self::DriveStream> {
        let req = request.into_inner();
        let session = self.registry.get(&req.session_id)?;
        if !req.shm_plant.is_empty() {
            return self.drive_shm(session, req).await;
        }
        let plan = DrivePlan::new(
            &session,
            req.start,
            req.target,
            req.dt,
            self.max_steps(req.max_steps)?,
            self.registry.config.defaults.stall_window,
        )?;
        let guard = session.start_stream(self.registry.config.limits.max_streams_per_session)?;
        Ok(self.spawn_stream(move |this, tx| async move {
            let _guard = guard;
            tracing::info!(session = %session.id, max_steps = plan.max_steps, "drive started");
            let s = session.clone();
            let out = tx.clone();
            let draining = this.registry.draining.clone();
            let r = crate::service::drive::run(session, plan, |step| {
                let (out, s) = (out.clone(), s.clone());
                let step = step_to_proto(step, draining.is_cancelled());
                async move { send_or_cancel(&out, step, &s).await }
            });
            let r = tokio::select! {
                r = r => r,
                _ = tx.closed() => Ok(()),
            };
            r.inspect_err(|e| tracing::debug!(error = %e, "drive ended with an error"))
        }))
    }

    type LearnStream = ReceiverStream<Result<proto::LearnProgress, Status>>;

    async fn learn(&self, request: Request<proto::LearnRequest>) -> Reply<Self::LearnStream> {
        let req = request.into_inner();
        let session = self.registry.get(&req.session_id)?;
        let limits = &self.registry.config.limits;
        let plan = spec::learn_plan(&req, session.preset, limits)?.fit(&session, limits)?;
        if plan.save_as.is_some() && !self.registry.weights.can_publish() {
            return Err(ServiceError::NoWeights(
                "save_as needs a weights directory: start the server with `neuropilot serve --weights DIR`"
                    .into(),
            )
            .into());
        }
        if let Some(name) = plan.save_as.clone() {
            // refused before any work: an existing name without overwrite, a new name past the
            // store's bound (the store may read its directory: off the async workers)
            let rules = crate::service::SaveRules {
                overwrite: plan.overwrite,
                max_names: limits.max_weights_names,
            };
            let store = self.registry.weights.clone();
            self.registry
                .compute(move || store.check_save(&name, rules))
                .await??;
        }
        let source = plan.shm_plant.clone().map(|name| {
            crate::shm::attach::babbling_source(
                name,
                crate::shm::BridgeConfig::from_runtime(&self.registry.config.runtime),
            )
        });
        let guard = session.start_stream(self.registry.config.limits.max_streams_per_session)?;
        Ok(self.spawn_stream(move |this, tx| async move {
            let _guard = guard;
            let out = tx.clone();
            crate::service::learning::run(
                this.registry.clone(),
                session,
                plan,
                source,
                |report| {
                    let out = out.clone();
                    async move { out.send(Ok(report_to_proto(&report))).await.is_ok() }
                },
                tx.closed(),
            )
            .await
            .inspect_err(|e| tracing::info!(error = %e, "learning ended with an error"))
        }))
    }

    async fn get_field(&self, request: Request<proto::FieldRequest>) -> Reply<proto::Field> {
        let req = request.into_inner();
        let session = self.registry.get(&req.session_id)?;
        let world = session.world();
        let k = req.samples_per_axis as usize;
        let samples = (k as u64).saturating_pow(session.net.disc.dim() as u32);
        let limits = &self.registry.config.limits;
        let max = limits.max_field_samples as u64;
        if k > 0 && samples > max {
            return Err(ServiceError::Limit(format!(
                "samples_per_axis = {k} is {samples} sample points; this server allows {max}"
            ))
            .into());
        }
        let work = (samples + 1).saturating_mul(session.net.disc.len() as u64);
        if work > limits.max_field_work {
            return Err(ServiceError::Limit(format!(
                "samples_per_axis = {k}: {samples} sample points on {} neurons are {work} units \
                 of work; this server allows {}",
                session.net.disc.len(),
                limits.max_field_work
            ))
            .into());
        }
        // stops between sample points once the client stops waiting
        let f = self
            .registry
            .compute_cancellable(move |cancel| {
                // coding the state and the target visits their receptive fields: not on a gRPC
                // worker
                world.check_pair(
                    &session.net.disc,
                    &session.net.coder,
                    session.field,
                    "state",
                    &req.state,
                    &req.target,
                )?;
                crate::service::field::compute(
                    &session,
                    &world,
                    &req.state,
                    &req.target,
                    k,
                    Arc::new(move || cancel.is_cancelled()),
                )
            })
            .await??;
        Ok(Response::new(proto::Field {
            cells: f.map.cells,
            activity: f.map.activity,
            active: f.map.active,
            points: f.points,
            velocities: f.velocities,
            centres: Vec::new(),
        }))
    }
}

/// The registry as the dashboard sees it (the telemetry's narrow interface).
pub struct RegistryView(pub Arc<Registry>);

impl Observatory for RegistryView {
    fn hub(&self) -> &crate::telemetry::Hub {
        &self.0.hub
    }

    fn sessions(&self) -> Vec<SessionSummary> {
        self.0
            .list()
            .iter()
            .map(|s| SessionSummary {
                id: s.id.clone(),
                dimensions: s.net.disc.dim(),
                neurons: s.net.disc.len(),
                solver: s.net.solver.clone(),
                streams: s.streams(),
            })
            .collect()
    }

    fn field(&self, session: &str, state: Vec<f64>, target: Vec<f64>) -> FieldFuture<'_> {
        let id = session.to_string();
        Box::pin(async move {
            let s = self.0.get(&id)?;
            let world = s.world();
            let (lower, upper) = (s.net.disc.lower().to_vec(), s.net.disc.upper().to_vec());
            let f = self
                .0
                .compute_cancellable(move |cancel| {
                    crate::service::field::compute(
                        &s,
                        &world,
                        &state,
                        &target,
                        0,
                        Arc::new(move || cancel.is_cancelled()),
                    )
                })
                .await??;
            Ok(FieldView {
                map: f.map,
                lower,
                upper,
            })
        })
    }
}
