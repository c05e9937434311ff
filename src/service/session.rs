//! Sessions and their registry.
//!
//! A [`Session`] owns its lattice, plant, current world (obstacles + free space) and the handle to
//! its layer pipeline. The [`Registry`] keeps sessions in a `DashMap`, accounts sessions and
//! memory against the limits (released when a session is dropped), and closes sessions: closing
//! cancels the session's token, so its streams end and drop their handles, and the actors stop
//! once the last handle is gone.

use super::actors::adaptation::{AdaptationHandle, AdaptationInit, Observed};
use super::actors::control::{ControlHandle, ControlInit};
use super::actors::discretizing::{
    DiscretizingHandle, DiscretizingInit, DiscretizingMsg, LayerLease,
};
use super::actors::interneuron::{InterneuronHandle, InterneuronSettings};
use super::actors::TickReply;
use super::config::ServiceConfig;
use super::proto;
use super::spec;
use super::status::ServiceError;
use super::weights::{CommandCell, WeightsStore};
use crate::model::closed_loop::{free_mask, ControllerConfig, FieldMode, SpeedProfile};
use crate::model::coding::{Blob, CoarseCoder};
use crate::model::discretizing::{DiscretizingLayer, LayerSettings};
use crate::model::freespace::FreeSpace;
use crate::model::grid::{Discretization, Lattice};
use crate::model::obstacles::Obstacles;
use crate::model::plant::Plant;
use crate::model::relax::RelaxOptions;
use crate::model::ModelError;
use crate::telemetry::hub::{Hub, TickRecord};
use dashmap::DashMap;
use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Instant;
use tokio::sync::oneshot;
use tokio_util::sync::CancellationToken;

/// A session's current obstacles and free space.
#[derive(Debug, Clone)]
pub struct World {
    /// Obstacles.
    pub obstacles: Arc<Obstacles>,
    /// Free space.
    pub space: Arc<FreeSpace>,
}

impl World {
    /// Builds the free space of `obstacles` on `disc` (CPU: one pass over all neurons), with the
    /// library controller's default obstacle threshold and the world's `clearance` (state units;
    /// `None` = half a spacing).
    pub fn build(
        disc: &Lattice,
        obstacles: Obstacles,
        clearance: Option<f64>,
    ) -> Result<Self, ModelError> {
        let c = ControllerConfig::default();
        let mask = free_mask(disc, &obstacles, c.obstacle_threshold, clearance)?;
        let space = FreeSpace::new(disc, &mask)?;
        Ok(World {
            obstacles: Arc::new(obstacles),
            space: Arc::new(space),
        })
    }

    /// Checks a point: dimension, finite, in the box, not in an obstacle.
    pub fn check_point(&self, disc: &Lattice, what: &str, q: &[f64]) -> Result<(), ModelError> {
        disc.check_point(what, q)?;
        if self.obstacles.contains(q) {
            return Err(ModelError::InObstacle {
                what: what.into(),
                point: q.to_vec(),
            });
        }
        Ok(())
    }

    /// Checks a start/target pair, including that they are connected in free space.
    pub fn check_pair(
        &self,
        disc: &Lattice,
        coder: &CoarseCoder,
        start_what: &str,
        start: &[f64],
        target: &[f64],
    ) -> Result<(), ModelError> {
        self.check_point(disc, start_what, start)?;
        self.check_point(disc, "target", target)?;
        let (mut s, mut t) = (Blob::default(), Blob::default());
        coder.code(disc, &self.space, start_what, start, &mut s)?;
        coder.code(disc, &self.space, "target", target, &mut t)?;
        if s.component != t.component {
            return Err(ModelError::NoPath {
                start_what: start_what.into(),
                start_component: s.component,
                target_component: t.component,
            });
        }
        Ok(())
    }
}

/// Shared counters behind the limits.
#[derive(Debug, Default)]
pub struct Usage {
    sessions: AtomicUsize,
    bytes: AtomicU64,
}

/// A reservation of one session and some bytes, released on drop.
#[derive(Debug)]
pub struct Reservation {
    usage: Arc<Usage>,
    bytes: u64,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.usage.sessions.fetch_sub(1, Ordering::AcqRel);
        self.usage.bytes.fetch_sub(self.bytes, Ordering::AcqRel);
    }
}

/// One session.
pub struct Session {
    /// Its id.
    pub id: String,
    /// The lattice.
    pub disc: Arc<Lattice>,
    /// Receptive fields.
    pub coder: CoarseCoder,
    /// The plant model (for Drive and prewired commands).
    pub plant: Arc<dyn Plant>,
    /// Tracked speed.
    pub speed: SpeedProfile,
    /// Reach tolerance.
    pub tolerance: f64,
    /// Solver name.
    pub solver: String,
    /// Relaxation options.
    pub relax: RelaxOptions,
    /// Which equilibrium the control follows.
    pub field: FieldMode,
    /// The world's clearance from obstacles (state units; `None` = half a spacing).
    pub clearance: Option<f64>,
    /// The shape of the world's occupancy grid, when it has one (UpdateWorld keeps it).
    pub grid_shape: Option<Vec<usize>>,
    /// The command connections in use (read by the control layer every tick).
    pub commands: Arc<CommandCell>,
    adapter: Option<AdaptationHandle>,
    world: RwLock<World>,
    pipeline: DiscretizingHandle,
    /// Cancelled when the session closes (a child of the server's token).
    pub cancel: CancellationToken,
    streams: AtomicU32,
    last_used: AtomicU64,
    born: Instant,
    reservation: Reservation,
    /// The session's root span (telemetry): every tick's spans descend from it, so a trace file
    /// shows each session on its own track.
    pub span: tracing::Span,
    hub: Arc<Hub>,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session").field("id", &self.id).finish()
    }
}

/// Counts a running stream while alive.
#[derive(Debug)]
pub struct StreamGuard(Arc<Session>);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.streams.fetch_sub(1, Ordering::AcqRel);
        self.0.touch();
    }
}

impl Session {
    /// The current world.
    pub fn world(&self) -> World {
        self.world.read().expect("world lock").clone()
    }

    /// Records activity (for the idle timeout).
    pub fn touch(&self) {
        self.last_used
            .store(self.born.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    /// Milliseconds since the last activity.
    pub fn idle_ms(&self) -> u64 {
        (self.born.elapsed().as_millis() as u64)
            .saturating_sub(self.last_used.load(Ordering::Relaxed))
    }

    /// Streams running now.
    pub fn streams(&self) -> u32 {
        self.streams.load(Ordering::Acquire)
    }

    /// Registers a stream, within the per-session limit.
    pub fn start_stream(self: &Arc<Self>, max: usize) -> Result<StreamGuard, ServiceError> {
        let before = self.streams.fetch_add(1, Ordering::AcqRel);
        let guard = StreamGuard(self.clone());
        if before as usize >= max {
            return Err(ServiceError::Limit(format!(
                "session {} already runs {before} streams (limit {max})",
                self.id
            )));
        }
        self.touch();
        Ok(guard)
    }

    /// The session's description.
    pub fn info(&self) -> proto::SessionInfo {
        let w = self.world();
        proto::SessionInfo {
            session_id: self.id.clone(),
            dimensions: self.disc.dim() as u32,
            controls: self.plant.controls() as u32,
            neurons: self.disc.len() as u64,
            active_neurons: w.space.len() as u64,
            interneurons: w.space.connections() as u64,
            solver: self.solver.clone(),
            tolerance: self.tolerance,
            speed: self.speed.speed,
            lower: self.disc.lower().to_vec(),
            upper: self.disc.upper().to_vec(),
            cells: self.disc.cells().iter().map(|&k| k as u32).collect(),
            active_streams: self.streams(),
            memory_bytes: self.reservation.bytes,
            plant: self.plant.describe(),
            field: self.field.name().into(),
            clearance: self
                .clearance
                .unwrap_or_else(|| 0.5 * self.disc.spacing().iter().cloned().fold(0.0, f64::max)),
            commands: {
                let (src, _) = self.commands.describe();
                if self.adapter.is_some() && !src.ends_with("+adapting") {
                    format!("{src}+adapting")
                } else {
                    src
                }
            },
            commands_version: self.commands.describe().1,
            adapted_movements: self
                .adapter
                .as_ref()
                .map_or(0, |a| a.stats().learned.load(Ordering::Relaxed)),
            command_error: None,
        }
    }

    /// Hands a movement observed while controlling to online adaptation (when the session
    /// adapts); never blocks. Movements that leave free space are not learned from.
    pub fn observe_movement(&self, before: &[f64], control: &[f64], after: &[f64], dt: f64) {
        let Some(a) = &self.adapter else { return };
        if !(dt > 0.0 && dt.is_finite()) || control.len() != self.plant.controls() {
            return;
        }
        let w = self.world();
        if w.check_point(&self.disc, "after", after).is_err()
            || w.check_point(&self.disc, "before", before).is_err()
        {
            return;
        }
        a.offer(Observed {
            movement: crate::model::learning::Movement {
                before: before.to_vec(),
                control: control.to_vec(),
                after: after.to_vec(),
                dt,
            },
            space: w.space,
            obstacles: w.obstacles,
        });
    }

    /// True when the session adapts its commands online.
    pub fn adapts(&self) -> bool {
        self.adapter.is_some()
    }

    /// Borrows the session's layer runtime for a bridge thread that will drive the layer actors
    /// itself ([`LayerLease`]); None when another bridge holds it.
    pub async fn lend_layers(&self) -> Option<LayerLease> {
        self.pipeline.lend().await
    }

    /// One tick through the three layers. Ends with [`ServiceError::SessionClosed`] when the
    /// session closes meanwhile.
    pub async fn tick(
        &self,
        seq: u64,
        state: Vec<f64>,
        target: Vec<f64>,
    ) -> Result<TickReply, ServiceError> {
        let (reply, rx) = oneshot::channel();
        let closed = || ServiceError::SessionClosed(self.id.clone());
        let t0 = Instant::now();
        // the dashboard keeps the path: copy the (small) vectors only when it is on
        let seen = self.hub.enabled().then(|| (state.clone(), target.clone()));
        let span = tracing::Span::current();
        tokio::select! {
            biased;
            _ = self.cancel.cancelled() => return Err(closed()),
            sent = self.pipeline.send(DiscretizingMsg::Tick { seq, state, target, reply, span }) => sent?,
        }
        let r = tokio::select! {
            biased;
            r = rx => r.map_err(|_| ServiceError::Internal("the layer pipeline dropped a tick".into()))?,
            _ = self.cancel.cancelled() => Err(closed()),
        };
        if let Ok(reply) = &r {
            let tick_ns = t0.elapsed().as_nanos().min(u64::MAX as u128) as u64;
            crate::telemetry::metrics::record_tick(
                &reply.timings_ns,
                tick_ns,
                reply.solve.solver,
                reply.solve.iterations,
            );
            if let Some((state, target)) = &seen {
                self.hub.record(TickRecord {
                    session: &self.id,
                    seq,
                    state,
                    target,
                    layer_ns: reply.timings_ns,
                    tick_ns,
                    solver: reply.solve.solver,
                    iterations: reply.solve.iterations,
                    distance: reply.distance,
                });
            }
        }
        r
    }

    /// Replaces the obstacles (same lattice); ticks sent after this returns use them.
    pub async fn set_world(&self, world: World) -> Result<(), ServiceError> {
        let (done, rx) = oneshot::channel();
        *self.world.write().expect("world lock") = world.clone();
        self.pipeline
            .send(DiscretizingMsg::SetWorld {
                space: world.space,
                obstacles: world.obstacles,
                done,
            })
            .await?;
        tokio::select! {
            _ = rx => Ok(()),
            _ = self.cancel.cancelled() => Err(ServiceError::SessionClosed(self.id.clone())),
        }
    }
}

/// All sessions of a server.
pub struct Registry {
    sessions: DashMap<String, Arc<Session>>,
    usage: Arc<Usage>,
    /// The configuration.
    pub config: ServiceConfig,
    /// Learned weights.
    pub weights: Arc<dyn WeightsStore>,
    /// Cancelled at server shutdown.
    pub shutdown: CancellationToken,
    /// What the dashboard shows (disabled unless `telemetry.dashboard` is set).
    pub hub: Arc<Hub>,
    next_id: AtomicU64,
    seed: u64,
}

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Registry {
    /// An empty registry.
    pub fn new(
        config: ServiceConfig,
        weights: Arc<dyn WeightsStore>,
        shutdown: CancellationToken,
    ) -> Self {
        let seed = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0)
            ^ (std::process::id() as u64) << 32;
        let hub = Arc::new(Hub::new(
            config.telemetry.dashboard.is_some(),
            config.telemetry.dashboard_path_points,
        ));
        Registry {
            sessions: DashMap::new(),
            usage: Arc::new(Usage::default()),
            hub,
            config,
            weights,
            shutdown,
            next_id: AtomicU64::new(1),
            seed,
        }
    }

    fn reserve(&self, bytes: u64) -> Result<Reservation, ServiceError> {
        let limits = &self.config.limits;
        let before = self.usage.sessions.fetch_add(1, Ordering::AcqRel);
        let before_bytes = self.usage.bytes.fetch_add(bytes, Ordering::AcqRel);
        let r = Reservation {
            usage: self.usage.clone(),
            bytes,
        };
        if before >= limits.max_sessions {
            return Err(ServiceError::Limit(format!(
                "{before} sessions are open (limit {})",
                limits.max_sessions
            )));
        }
        if before_bytes + bytes > limits.max_total_memory_bytes {
            return Err(ServiceError::Limit(format!(
                "this session needs about {bytes} bytes; {before_bytes} of {} are in use",
                limits.max_total_memory_bytes
            )));
        }
        Ok(r)
    }

    fn grow(&self, r: &mut Reservation, extra: u64) -> Result<(), ServiceError> {
        let before = self.usage.bytes.fetch_add(extra, Ordering::AcqRel);
        r.bytes += extra;
        let max = self.config.limits.max_total_memory_bytes;
        if before + extra > max {
            return Err(ServiceError::Limit(format!(
                "this session's solver needs {extra} more bytes; {before} of {max} are in use"
            )));
        }
        Ok(())
    }

    /// Creates a session (CPU-heavy parts on the blocking pool) and registers it.
    pub async fn create(
        self: &Arc<Self>,
        req: proto::CreateSessionRequest,
    ) -> Result<Arc<Session>, ServiceError> {
        if self.shutdown.is_cancelled() {
            return Err(ServiceError::ShuttingDown);
        }
        let plan = spec::SessionPlan::new(&req, self.weights.as_ref(), &self.config)?;
        let disc = Arc::new(plan.lattice);
        let reservation = self.reserve(spec::estimate_session_bytes(
            disc.len(),
            disc.max_neighbours(),
        ))?;
        let (coder, plant, settings, clearance, obstacles) = (
            plan.coder,
            plan.plant,
            plan.settings,
            plan.clearance,
            plan.obstacles,
        );
        let grid_shape = spec::grid_shape_of(&obstacles);
        let d = disc.clone();
        let layer_settings = LayerSettings {
            coder,
            field: settings.field,
            wall_guard: ControllerConfig::default().wall_guard,
            relax: settings.relax,
            solver: settings.solver.clone(),
        };
        let (world, layer) = tokio::task::spawn_blocking(move || {
            let world = World::build(&d, obstacles, clearance)?;
            let mut layer = DiscretizingLayer::new(
                d,
                world.space.clone(),
                world.obstacles.clone(),
                layer_settings,
                None,
            )?;
            // per-layout work (a factorization, a hierarchy) now, so that its memory is counted
            layer.prepare()?;
            Ok::<_, ModelError>((world, layer))
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("building the free space: {e}")))??;
        let mut reservation = reservation;
        self.grow(&mut reservation, layer.solver_bytes() as u64)?;
        let n = self.next_id.fetch_add(1, Ordering::Relaxed);
        let id = format!("s{n}-{:012x}", mix(self.seed ^ n) & 0xffff_ffff_ffff);
        let cap = self.config.runtime.channel_capacity;
        let commands = Arc::new(CommandCell::new(
            settings.commands,
            settings.source,
            settings.follow,
            disc.connection_ids(),
            plant.controls(),
        ));
        let adapter = match settings.adapt {
            Some(a) => Some(AdaptationHandle::spawn(AdaptationInit {
                session: id.clone(),
                disc: disc.clone(),
                coder,
                plant: plant.clone(),
                solver: settings.solver.clone(),
                relax: settings.relax,
                settings: a,
                commands: commands.clone(),
                capacity: 1024,
            })?),
            None => None,
        };
        let defaults = ControllerConfig::default();
        let pipeline = DiscretizingHandle::spawn(
            DiscretizingInit {
                session: id.clone(),
                layer,
                capacity: cap,
            },
            // interneuron and control run on the discretizing actor's layer thread
            || {
                let control = ControlHandle::spawn(ControlInit {
                    session: id.clone(),
                    disc: disc.clone(),
                    commands: commands.clone(),
                    speed: settings.speed,
                    tolerance: settings.tolerance,
                    capacity: cap,
                });
                InterneuronHandle::spawn(
                    id.clone(),
                    disc.clone(),
                    InterneuronSettings {
                        rectification: defaults.rectification,
                        normalise: defaults.normalise_flows,
                    },
                    cap,
                    control,
                )
            },
        )?;
        let session = Arc::new(Session {
            id: id.clone(),
            disc,
            coder,
            plant,
            speed: settings.speed,
            tolerance: settings.tolerance,
            solver: settings.solver,
            relax: settings.relax,
            field: settings.field,
            clearance,
            grid_shape,
            commands,
            adapter,
            world: RwLock::new(world),
            pipeline,
            cancel: self.shutdown.child_token(),
            streams: AtomicU32::new(0),
            last_used: AtomicU64::new(0),
            born: Instant::now(),
            reservation,
            span: tracing::info_span!(parent: None, "session", session = %id),
            hub: self.hub.clone(),
        });
        self.sessions.insert(id.clone(), session.clone());
        crate::telemetry::metrics::set_sessions(self.sessions.len());
        let info = session.info();
        tracing::info!(
            session = %id,
            neurons = info.neurons,
            active = info.active_neurons,
            plant = %info.plant,
            solver = %info.solver,
            "session created"
        );
        Ok(session)
    }

    /// The session called `id`.
    pub fn get(&self, id: &str) -> Result<Arc<Session>, ServiceError> {
        if id.is_empty() {
            return Err(ServiceError::invalid("session_id is required"));
        }
        let s = self
            .sessions
            .get(id)
            .map(|s| s.clone())
            .ok_or_else(|| ServiceError::SessionNotFound(id.to_string()))?;
        s.touch();
        Ok(s)
    }

    /// All sessions, by id.
    pub fn list(&self) -> Vec<Arc<Session>> {
        let mut v: Vec<_> = self.sessions.iter().map(|e| e.value().clone()).collect();
        v.sort_by(|a, b| a.id.cmp(&b.id));
        v
    }

    /// Closes a session: removes it and ends its streams; its actors stop when the last handle goes.
    pub fn close(&self, id: &str, why: &str) -> Result<Arc<Session>, ServiceError> {
        if id.is_empty() {
            return Err(ServiceError::invalid("session_id is required"));
        }
        let (_, s) = self
            .sessions
            .remove(id)
            .ok_or_else(|| ServiceError::SessionNotFound(id.to_string()))?;
        s.cancel.cancel();
        self.hub.remove(id);
        crate::telemetry::metrics::set_sessions(self.sessions.len());
        tracing::info!(session = %id, reason = why, "session closed");
        Ok(s)
    }

    /// Closes sessions with no stream that have been idle longer than the configured timeout.
    pub fn reap_idle(&self) -> usize {
        let timeout = self.config.runtime.idle_timeout_secs;
        if timeout == 0 {
            return 0;
        }
        let idle: Vec<String> = self
            .sessions
            .iter()
            .filter(|e| e.streams() == 0 && e.idle_ms() > timeout * 1000)
            .map(|e| e.key().clone())
            .collect();
        idle.iter()
            .filter(|id| self.close(id, "idle").is_ok())
            .count()
    }

    /// Closes every session (server shutdown).
    pub fn close_all(&self) {
        let ids: Vec<String> = self.sessions.iter().map(|e| e.key().clone()).collect();
        for id in ids {
            let _ = self.close(&id, "server shutdown");
        }
    }

    /// Number of open sessions.
    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    /// True when no session is open.
    pub fn is_empty(&self) -> bool {
        self.sessions.is_empty()
    }

    /// Estimated bytes held by all sessions (including ones closed but still finishing a stream).
    pub fn memory_bytes(&self) -> u64 {
        self.usage.bytes.load(Ordering::Acquire)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::weights::NoWeights;

    fn request() -> proto::CreateSessionRequest {
        proto::CreateSessionRequest {
            world: Some(proto::WorldSpec {
                lower: vec![0.0, 0.0],
                upper: vec![1.0, 1.0],
                cells: vec![8, 8],
                ..Default::default()
            }),
            plant: Some(proto::PlantSpec {
                kind: Some(proto::plant_spec::Kind::Linear(
                    proto::LinearPlant::default(),
                )),
            }),
            controller: None,
        }
    }

    #[tokio::test]
    async fn closing_frees_the_session_and_its_memory() {
        let reg = Arc::new(Registry::new(
            ServiceConfig::default(),
            Arc::new(NoWeights),
            CancellationToken::new(),
        ));
        let s = reg.create(request()).await.unwrap();
        assert!(reg.memory_bytes() > 0);
        let r = s.tick(0, vec![0.8, 0.8], vec![0.2, 0.2]).await.unwrap();
        assert_eq!(r.control.len(), 4);
        let weak = Arc::downgrade(&s);
        let id = s.id.clone();
        drop(s);
        let closed = reg.close(&id, "test").unwrap();
        assert!(closed.cancel.is_cancelled());
        assert!(closed
            .tick(1, vec![0.8, 0.8], vec![0.2, 0.2])
            .await
            .is_err());
        drop(closed);
        assert!(
            weak.upgrade().is_none(),
            "nothing holds the session any more"
        );
        assert_eq!(reg.memory_bytes(), 0);
        assert!(reg.is_empty());
    }
}
