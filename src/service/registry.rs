//! The sessions of a server: a `DashMap` by id, limits and memory accounting (a reservation
//! released when the session is dropped), creation from a [`SessionPlan`], closing (which cancels
//! the session's token, so its streams end and drop their handles, and its actors stop once the
//! last handle is gone) and the reaping of idle sessions.

use super::config::ServiceConfig;
use super::error::ServiceError;
use super::plan::{grid_shape_of, SessionPlan};
use super::session::{Session, World};
use super::weights::WeightsStore;
use super::worlds::{FieldCache, Found, WorldFields, WorldInputs, WorldKey, Worlds};
use crate::layers::adaptation::{AdaptationHandle, AdaptationInit};
use crate::layers::commands::CommandCell;
use crate::layers::control::ControlSettings;
use crate::layers::discretizing::{DiscretizingHandle, LayersInit};
use crate::layers::interneuron::InterneuronSettings;
use crate::model::babbling::Network;
use crate::model::closed_loop::ControllerConfig;
use crate::model::discretizing::{DiscretizingLayer, LayerSettings};
use crate::model::grid::Discretization;
use crate::telemetry::hub::Hub;
use dashmap::DashMap;
use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Instant;
use tokio_util::sync::CancellationToken;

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
    /// Whether it holds a session's place too (else only bytes, for a job or a world).
    session: bool,
    /// `limits.max_total_memory_bytes`, for growing.
    max: u64,
}

impl Reservation {
    /// The bytes reserved.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Reserves `extra` bytes more; an `Err` says how much is in use against the limit (the
    /// bytes stay counted until the reservation is dropped either way).
    pub fn grow(&mut self, extra: u64) -> Result<(), String> {
        let before = self.usage.bytes.fetch_add(extra, Ordering::AcqRel);
        self.bytes += extra;
        if before.saturating_add(extra) > self.max {
            return Err(format!(
                "{before} of {} bytes are in use on this server",
                self.max
            ));
        }
        Ok(())
    }
}

impl Reservation {
    /// Gives back `bytes` of it (at most what it holds).
    pub fn shrink(&mut self, bytes: u64) {
        let bytes = bytes.min(self.bytes);
        self.usage.bytes.fetch_sub(bytes, Ordering::AcqRel);
        self.bytes -= bytes;
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        if self.session {
            self.usage.sessions.fetch_sub(1, Ordering::AcqRel);
        }
        self.usage.bytes.fetch_sub(self.bytes, Ordering::AcqRel);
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
    /// Cancelled when the server starts draining (told to stop): new sessions are refused, the
    /// running streams go on, their replies say `draining`, until `shutdown`.
    pub draining: CancellationToken,
    /// Cancelled when a draining server's Learn jobs that save must stop babbling, so that
    /// their saves end within the grace period.
    pub wind_up: CancellationToken,
    /// What the dashboard shows (disabled unless `telemetry.dashboard` is set).
    pub hub: Arc<Hub>,
    /// Jobs that must finish before the process exits (a Learn, through its save): a server
    /// stopping waits for them within its grace period.
    pub jobs: tokio_util::task::TaskTracker,
    /// The runtime the sessions' layer actors run on (see [`crate::layers`]).
    layers: Option<tokio::runtime::Runtime>,
    save_locks: DashMap<String, Arc<tokio::sync::Mutex<()>>>,
    next_id: AtomicU64,
    seed: u64,
    /// Compute threads (`runtime.compute_threads`): a permit per running computation.
    compute_slots: Arc<tokio::sync::Semaphore>,
    /// Computations admitted (running or waiting for a permit); bounded by the threads plus
    /// `runtime.compute_queue`.
    compute_admitted: Arc<AtomicUsize>,
    compute_threads: usize,
    /// Learn jobs (`limits.max_learn_jobs`): a permit per running job.
    learn_slots: Arc<tokio::sync::Semaphore>,
    learn_jobs_max: usize,
    /// The worlds the sessions hold, shared where equal.
    pub worlds: Worlds,
    /// The fields relaxed for a target, shared by the sessions of a world
    /// (`limits.max_field_cache_bytes`).
    pub fields: Arc<FieldCache>,
    /// The fleets whose members avoid each other.
    pub fleets: super::fleets::Fleets,
    /// Where the sessions' long ticks run.
    long_ticks: crate::layers::discretizing::LongTicks,
}

/// A place in a counter, given back on drop (where the work it stands for really ends).
struct Counted(Arc<AtomicUsize>);

impl Drop for Counted {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// A running Learn job's places: one of the server's and one of its session's, given back when
/// the job's thread ends.
pub struct LearnSlot {
    _server: tokio::sync::OwnedSemaphorePermit,
    session: Arc<AtomicU32>,
}

impl Drop for LearnSlot {
    fn drop(&mut self) {
        self.session.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Drop for Registry {
    fn drop(&mut self) {
        // the registry may be dropped inside an async context, where a runtime must not block
        if let Some(rt) = self.layers.take() {
            rt.shutdown_background();
        }
    }
}

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Registry {
    /// An empty registry, with its layers runtime. Fails only when the runtime's threads cannot
    /// be started.
    pub fn new(
        config: ServiceConfig,
        weights: Arc<dyn WeightsStore>,
        shutdown: CancellationToken,
    ) -> Result<Self, ServiceError> {
        let layer_threads = super::config::or_cores(config.runtime.layer_threads);
        let layers = crate::layers::runtime(layer_threads)
            .map_err(|e| ServiceError::Internal(format!("cannot start the layers runtime: {e}")))?;
        let seed = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0)
            ^ (std::process::id() as u64) << 32;
        let compute_threads = super::config::or_cores(config.runtime.compute_threads);
        let learn_jobs_max = super::config::or_cores(config.limits.max_learn_jobs);
        let long_ticks =
            crate::layers::discretizing::LongTicks::new(layers.handle().clone(), layer_threads);
        let hub = Arc::new(Hub::new(
            config.telemetry.dashboard.is_some(),
            config.telemetry.dashboard_path_points,
        ));
        let usage = Arc::new(Usage::default());
        let fields = Arc::new(FieldCache::new(
            config.limits.max_field_cache_bytes,
            Reservation {
                usage: usage.clone(),
                bytes: 0,
                session: false,
                max: config.limits.max_total_memory_bytes,
            },
        ));
        Ok(Registry {
            sessions: DashMap::new(),
            usage,
            hub,
            config,
            weights,
            shutdown,
            jobs: tokio_util::task::TaskTracker::new(),
            layers: Some(layers),
            draining: CancellationToken::new(),
            wind_up: CancellationToken::new(),
            save_locks: DashMap::new(),
            next_id: AtomicU64::new(1),
            seed,
            compute_slots: Arc::new(tokio::sync::Semaphore::new(compute_threads)),
            compute_admitted: Arc::new(AtomicUsize::new(0)),
            compute_threads,
            learn_slots: Arc::new(tokio::sync::Semaphore::new(learn_jobs_max)),
            learn_jobs_max,
            long_ticks,
            worlds: Worlds::default(),
            fields,
            fleets: Default::default(),
        })
    }

    fn layers(&self) -> &tokio::runtime::Handle {
        self.layers.as_ref().expect("held until drop").handle()
    }

    fn reserve(&self, bytes: u64) -> Result<Reservation, ServiceError> {
        let limits = &self.config.limits;
        let before = self.usage.sessions.fetch_add(1, Ordering::AcqRel);
        let before_bytes = self.usage.bytes.fetch_add(bytes, Ordering::AcqRel);
        let r = Reservation {
            usage: self.usage.clone(),
            bytes,
            session: true,
            max: limits.max_total_memory_bytes,
        };
        if before >= limits.max_sessions {
            return Err(ServiceError::Limit(format!(
                "{before} sessions are open (limit {})",
                limits.max_sessions
            )));
        }
        if before_bytes.saturating_add(bytes) > limits.max_total_memory_bytes {
            return Err(ServiceError::Limit(format!(
                "this session needs about {bytes} bytes; {before_bytes} of {} are in use",
                limits.max_total_memory_bytes
            )));
        }
        Ok(r)
    }

    /// Reserves `bytes` for a job (a Learn's learner) until the reservation is dropped;
    /// RESOURCE_EXHAUSTED past `max_total_memory_bytes`.
    pub fn reserve_bytes(&self, bytes: u64) -> Result<Reservation, ServiceError> {
        let before = self.usage.bytes.fetch_add(bytes, Ordering::AcqRel);
        let max = self.config.limits.max_total_memory_bytes;
        let r = Reservation {
            usage: self.usage.clone(),
            bytes,
            session: false,
            max,
        };
        if before.saturating_add(bytes) > max {
            return Err(ServiceError::Limit(format!(
                "this job needs about {bytes} bytes; {before} of {max} are in use"
            )));
        }
        Ok(r)
    }

    /// The lock that serializes saves of the weights `name`.
    pub fn save_lock(&self, name: &str) -> Arc<tokio::sync::Mutex<()>> {
        // forget the locks no save holds, so that many names do not pile up locks
        self.save_locks
            .retain(|k, v| k == name || Arc::strong_count(v) > 1);
        self.save_locks
            .entry(name.to_string())
            .or_default()
            .value()
            .clone()
    }

    /// Creates a session from `plan` (the CPU-heavy parts on the layers runtime) and registers
    /// it.
    pub async fn create(self: &Arc<Self>, plan: SessionPlan) -> Result<Arc<Session>, ServiceError> {
        if self.shutdown.is_cancelled() || self.draining.is_cancelled() {
            return Err(ServiceError::ShuttingDown);
        }
        let reservation = self.reserve(plan.estimated_own_bytes())?;
        let disc = Arc::new(plan.lattice);
        let (coder, plant, settings, clearance) =
            (plan.coder, plan.plant, plan.settings, plan.clearance);
        let (radius, fleet) = (plan.radius, plan.fleet);
        let obstacles = Arc::new(plan.obstacles);
        let grid_shape = grid_shape_of(&obstacles);
        let layer_settings = LayerSettings {
            coder,
            field: settings.field,
            wall_guard: settings.preset.wall_guard(),
            relax: settings.relax,
            solver: settings.solver.clone(),
        };
        let found = self
            .world(
                &disc,
                &obstacles,
                clearance,
                settings.field,
                &settings.solver,
                settings.relax,
            )
            .await?;
        let world = found.world;
        let make_layer = {
            let (d, world, layer_settings) = (disc.clone(), world.clone(), layer_settings.clone());
            move || {
                DiscretizingLayer::new(
                    d,
                    world.space.clone(),
                    world.obstacles.clone(),
                    layer_settings,
                    Some(&world.prepared),
                )
            }
        };
        // a world just built: the layer's own vectors on the compute thread too; a shared one
        // has everything prepared, and a layer of it only takes its scratch
        let mut layer = if found.built {
            self.compute(make_layer).await??
        } else {
            make_layer()?
        };
        layer.set_target_fields(self.fields.clone());
        let n = self.next_id.fetch_add(1, Ordering::Relaxed);
        let id = format!("s{n}-{:012x}", mix(self.seed ^ n) & 0xffff_ffff_ffff);
        let fleet = if fleet.is_empty() {
            None
        } else {
            let member = self.fleets.join(&fleet, &world.id, &id, radius)?;
            layer.set_overlay(crate::model::fleet::Overlay::new(member.clone(), radius));
            Some(member)
        };
        let cap = self.config.runtime.channel_capacity;
        let commands = Arc::new(CommandCell::new(
            settings.commands,
            settings.source,
            settings.follow,
            disc.connection_ids(),
            plant.controls(),
        ));
        let net = Network {
            disc: disc.clone(),
            coder,
            plant: plant.clone(),
            solver: settings.solver.clone(),
            relax: settings.relax,
        };
        let adapter = match settings.adapt {
            Some(a) => Some(AdaptationHandle::spawn(
                self.layers(),
                AdaptationInit {
                    session: id.clone(),
                    net: net.clone(),
                    settings: a,
                    commands: commands.clone(),
                    capacity: 1024,
                },
            )?),
            None => None,
        };
        let defaults = ControllerConfig::default();
        let cancel = self.shutdown.child_token();
        let stop = cancel.clone();
        layer.set_cancelled(Arc::new(move || stop.is_cancelled()));
        let pipeline = DiscretizingHandle::spawn(
            self.layers(),
            LayersInit {
                session: id.clone(),
                layer,
                interneuron: InterneuronSettings {
                    rectification: defaults.rectification,
                    normalise: defaults.normalise_flows,
                },
                control: ControlSettings {
                    disc: disc.clone(),
                    commands: commands.clone(),
                    speed: settings.speed,
                    tolerance: settings.tolerance,
                },
                capacity: cap,
                long_ticks: self.long_ticks.clone(),
            },
        );
        let session = Arc::new(Session {
            id: id.clone(),
            net,
            speed: settings.speed,
            tolerance: settings.tolerance,
            field: settings.field,
            preset: settings.preset,
            clearance,
            radius,
            fleet,
            grid_shape,
            commands,
            adapter,
            world: RwLock::new(world),
            pipeline,
            cancel,
            streams: AtomicU32::new(0),
            learn_jobs: Arc::new(AtomicU32::new(0)),
            last_used: AtomicU64::new(0),
            born: Instant::now(),
            reservation,
            span: tracing::info_span!(parent: None, "session", session = %id),
            hub: self.hub.clone(),
        });
        self.hub.open(&id);
        self.sessions.insert(id.clone(), session.clone());
        crate::telemetry::metrics::set_sessions(self.sessions.len());
        tracing::info!(
            session = %id,
            neurons = session.net.disc.len(),
            active = session.world().space.len(),
            plant = %session.net.plant.describe(),
            solver = %session.net.solver,
            "session created"
        );
        Ok(session)
    }

    /// The world of `obstacles` on `disc` for a session's settings: an equal world already
    /// built is shared; else it is built here, once however many sessions ask for it at the same
    /// time, its memory reserved (the estimate before, the solver's set-up part by part as it
    /// is sized). The reservations go with the build: they are given back when the build really
    /// ends, not when the client stops waiting for it; a build whose client has gone stops at
    /// its next check (between its steps, inside the obstacle layout and the solver's set-up).
    pub async fn world(
        &self,
        disc: &Arc<crate::model::grid::Lattice>,
        obstacles: &Arc<crate::model::obstacles::Obstacles>,
        clearance: Option<f64>,
        field: crate::model::closed_loop::FieldMode,
        solver: &str,
        relax: crate::model::relax::RelaxOptions,
    ) -> Result<Found, ServiceError> {
        let key = WorldKey::of(WorldInputs {
            lattice: disc,
            obstacles,
            clearance,
            threshold: ControllerConfig::default().obstacle_threshold,
            field,
            solver,
            relax,
        });
        let estimate = super::plan::estimate_world_of(disc, obstacles);
        self.worlds
            .get_or_build(key, |id, key| {
                let (d, obstacles, solver) = (disc.clone(), obstacles.clone(), solver.to_string());
                async move {
                    let world_bytes = self.reserve_bytes(estimate)?;
                    let mut world = self
                        .compute_cancellable(move |cancel| {
                            World::build(
                                (id, Some(key)),
                                &d,
                                obstacles,
                                clearance,
                                field,
                                &solver,
                                &|| cancel.is_cancelled(),
                                world_bytes,
                            )
                        })
                        .await??;
                    let generation = world.space.generation();
                    world.fields =
                        Some(Arc::new(WorldFields::new(self.fields.clone(), generation)));
                    Ok(world)
                }
            })
            .await
    }

    /// Runs long blocking work (a babbling run) on the layers runtime's blocking pool.
    pub fn spawn_blocking(&self, work: impl FnOnce() + Send + 'static) {
        self.layers().spawn_blocking(work);
    }

    /// Runs CPU-heavy work off every async worker (on the layers runtime's blocking pool, so
    /// that neither gRPC nor the sessions' actors wait for it) and waits for it. At most
    /// `runtime.compute_threads` run at once and `runtime.compute_queue` wait; past that the
    /// request is RESOURCE_EXHAUSTED at once. Work still waiting when the caller goes away
    /// never starts; work that started holds its place until it ends.
    pub async fn compute<T: Send + 'static>(
        &self,
        work: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, ServiceError> {
        let admitted = self.compute_admitted.fetch_add(1, Ordering::AcqRel);
        let place = Counted(self.compute_admitted.clone());
        let queue = self.config.runtime.compute_queue;
        if admitted >= self.compute_threads + queue {
            return Err(ServiceError::Limit(format!(
                "the server's compute threads are busy: runtime.compute_threads = {} run and \
                 runtime.compute_queue = {queue} wait; try again later",
                self.compute_threads
            )));
        }
        let permit = self
            .compute_slots
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ServiceError::ShuttingDown)?;
        self.layers()
            .spawn_blocking(move || {
                let _held = (permit, place);
                work()
            })
            .await
            .map_err(|e| ServiceError::Internal(format!("a computation failed: {e}")))
    }

    /// A place for a Learn job on `session`, or RESOURCE_EXHAUSTED naming the limit when the
    /// server (`limits.max_learn_jobs`) or the session (`limits.max_learn_jobs_per_session`)
    /// runs as many as it may. The job's thread holds it until it ends.
    pub fn learn_slot(&self, session: &Session) -> Result<LearnSlot, ServiceError> {
        let per_session = self.config.limits.max_learn_jobs_per_session;
        let before = session.learn_jobs.fetch_add(1, Ordering::AcqRel);
        // from here on the slot gives the session's place back however this ends
        let server = match self.learn_slots.clone().try_acquire_owned() {
            Ok(p) => p,
            Err(_) => {
                session.learn_jobs.fetch_sub(1, Ordering::AcqRel);
                return Err(ServiceError::Limit(format!(
                    "{} Learn jobs run on this server; limits.max_learn_jobs allows {}",
                    self.learn_jobs_max, self.learn_jobs_max
                )));
            }
        };
        let slot = LearnSlot {
            _server: server,
            session: session.learn_jobs.clone(),
        };
        if before as usize >= per_session {
            return Err(ServiceError::Limit(format!(
                "{before} Learn jobs run on session {}; limits.max_learn_jobs_per_session allows \
                 {per_session}",
                session.id
            )));
        }
        Ok(slot)
    }

    /// [`Registry::compute`] for work that can stop early: `work` gets a token that is
    /// cancelled when the caller stops waiting (a cancelled request, a closed connection) and
    /// should ask it between its steps.
    pub async fn compute_cancellable<T: Send + 'static>(
        &self,
        work: impl FnOnce(CancellationToken) -> T + Send + 'static,
    ) -> Result<T, ServiceError> {
        let token = self.shutdown.child_token();
        let _cancel_on_drop = token.clone().drop_guard();
        self.compute(move || work(token)).await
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
        if let Some(member) = &s.fleet {
            member.leave();
        }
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

    /// True while a stream of some session or a job (a Learn) runs: what a draining server
    /// waits for.
    pub fn busy(&self) -> bool {
        !self.jobs.is_empty() || self.sessions.iter().any(|s| s.streams() > 0)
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

    /// A registry of `config` with no weights store, for the tests of this file.
    pub(super) fn registry_with(config: ServiceConfig) -> Arc<Registry> {
        Arc::new(Registry::new(config, Arc::new(NoWeights), CancellationToken::new()).unwrap())
    }

    fn plan() -> SessionPlan {
        let lattice = crate::model::grid::Lattice::unit(2, 8).unwrap();
        let obstacles = crate::model::obstacles::Obstacles::none(&lattice);
        let plant = Arc::new(crate::model::plant::LinearPlant::paper());
        SessionPlan::prewired(lattice, plant, obstacles).unwrap()
    }

    #[tokio::test]
    async fn closing_frees_the_session_and_its_memory() {
        let reg = registry_with(ServiceConfig::default());
        let s = reg.create(plan()).await.unwrap();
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

#[cfg(test)]
mod lent {
    use super::*;

    /// Ticks that arrive while a session's layers are lent (to a shared-memory drive) wait, at
    /// most `runtime.channel_capacity` of them; the next are refused at once, and the waiting ones
    /// are answered once the layers come back.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn ticks_waiting_for_lent_layers_are_bounded() {
        let mut config = ServiceConfig::default();
        config.runtime.channel_capacity = 2;
        let reg = super::tests::registry_with(config);
        let lattice = crate::model::grid::Lattice::unit(2, 8).unwrap();
        let obstacles = crate::model::obstacles::Obstacles::none(&lattice);
        let plant = Arc::new(crate::model::plant::LinearPlant::paper());
        let s = reg
            .create(SessionPlan::prewired(lattice, plant, obstacles).unwrap())
            .await
            .unwrap();
        let lease = s.lend_layers().await.expect("lent");
        let (tx, mut rx) = tokio::sync::mpsc::channel(64);
        for seq in 0..12 {
            let (s, tx) = (s.clone(), tx.clone());
            tokio::spawn(async move {
                let _ = tx
                    .send(s.tick(seq, vec![0.8, 0.8], vec![0.2, 0.2]).await)
                    .await;
            });
        }
        drop(tx);
        let guard = std::time::Duration::from_secs(20);
        let mut refused = 0;
        while refused < 4 {
            let r = tokio::time::timeout(guard, rx.recv())
                .await
                .expect("refusals come while the layers are lent")
                .expect("a reply");
            match r {
                Err(ServiceError::Limit(m)) => {
                    assert!(m.contains("runtime.channel_capacity"), "{m}");
                    refused += 1;
                }
                other => panic!("while lent: {other:?}"),
            }
        }
        drop(lease);
        let mut answered = 0;
        while let Some(r) = tokio::time::timeout(guard, rx.recv())
            .await
            .expect("hang guard")
        {
            match r {
                Ok(_) => answered += 1,
                Err(ServiceError::Limit(_)) => refused += 1,
                Err(e) => panic!("{e:?}"),
            }
        }
        assert_eq!(answered + refused, 12);
        assert!(answered >= 2, "the waiting ticks are answered: {answered}");
    }
}

#[cfg(test)]
mod stopping {
    use super::*;
    use crate::model::closed_loop::FieldMode;
    use crate::model::obstacles::{Obstacle, Obstacles};

    /// A world build asks whether it is still wanted all through its obstacle layout, not only
    /// between its steps: on a 256² lattice with a few hundred boxes (a pass of the neurons is
    /// 65 536 neurons × 400 tests) it asks at least once every 256 neurons of a pass, and once
    /// told to stop it ends with CANCELLED at that check.
    #[test]
    fn a_world_build_is_asked_all_through_its_layout() {
        let reg = super::tests::registry_with(ServiceConfig::default());
        let lattice = crate::model::grid::Lattice::unit(2, 256).unwrap();
        let boxes: Vec<Obstacle> = (0..400)
            .map(|k| {
                let (x, y) = ((k % 20) as f64 / 20.0, (k / 20) as f64 / 20.0);
                Obstacle::cuboid(&[x + 0.01, y + 0.01], &[x + 0.02, y + 0.02])
            })
            .collect();
        let obstacles = Obstacles::new(&[0.0, 0.0], &[1.0, 1.0], boxes).unwrap();
        let asked = AtomicUsize::new(0);
        let never = || {
            asked.fetch_add(1, Ordering::Relaxed);
            false
        };
        let world = World::build(
            ("w".into(), None),
            &lattice,
            Arc::new(obstacles.clone()),
            None,
            FieldMode::Dipole,
            "multigrid",
            &never,
            reg.reserve_bytes(0).unwrap(),
        );
        assert!(world.is_ok());
        let passes = 2; // the plain coverage and the clearance's
        let at_least = passes * lattice.len() / 256;
        let n = asked.load(Ordering::Relaxed);
        assert!(n >= at_least, "asked {n} times, want at least {at_least}");

        // stop at the tenth question: the build asks nothing more and is cancelled
        let asked = AtomicUsize::new(0);
        let tenth = || asked.fetch_add(1, Ordering::Relaxed) + 1 >= 10;
        let world = World::build(
            ("w".into(), None),
            &lattice,
            Arc::new(obstacles),
            None,
            FieldMode::Dipole,
            "multigrid",
            &tenth,
            reg.reserve_bytes(0).unwrap(),
        );
        assert!(
            matches!(
                world,
                Err(ServiceError::Model(crate::model::ModelError::Cancelled(_)))
            ),
            "{:?}",
            world.err()
        );
        assert_eq!(asked.load(Ordering::Relaxed), 10);
    }
}

#[cfg(test)]
mod shared {
    use super::*;
    use crate::model::grid::Lattice;
    use crate::model::obstacles::{Obstacle, Obstacles};

    fn plan(boxes: usize, clearance: Option<f64>) -> SessionPlan {
        let lattice = Lattice::unit(2, 24).unwrap();
        let items = (0..boxes)
            .map(|k| {
                let x = 0.2 + 0.15 * k as f64;
                Obstacle::cuboid(&[x, 0.3], &[x + 0.05, 0.7])
            })
            .collect();
        let obstacles = Obstacles::new(&[0.0, 0.0], &[1.0, 1.0], items).unwrap();
        let plant = Arc::new(crate::model::plant::LinearPlant::paper());
        let mut p = SessionPlan::prewired(lattice, plant, obstacles).unwrap();
        p.clearance = clearance;
        p
    }

    fn registry() -> Arc<Registry> {
        super::tests::registry_with(ServiceConfig::default())
    }

    /// Sessions whose built worlds are equal share one: one id, its memory counted once (the
    /// second session adds only its own state), and it goes when its last session does.
    #[tokio::test]
    async fn equal_worlds_are_built_once_and_counted_once() {
        let reg = registry();
        let a = reg.create(plan(3, None)).await.unwrap();
        let after_one = reg.memory_bytes();
        assert!(a.world_bytes() > 0 && a.memory_bytes() > 0);
        assert_eq!(after_one, a.memory_bytes() + a.world_bytes());
        // the default clearance is half a spacing: asking for it is the same world
        let half = 0.5 * a.net.disc.spacing()[0];
        let b = reg.create(plan(3, Some(half))).await.unwrap();
        assert_eq!(a.world().id, b.world().id);
        assert!(Arc::ptr_eq(&a.world().space, &b.world().space));
        assert_eq!(reg.memory_bytes(), after_one + b.memory_bytes());
        // another world: its own id and memory
        let c = reg.create(plan(2, None)).await.unwrap();
        assert_ne!(c.world().id, a.world().id);
        assert_eq!(
            reg.memory_bytes(),
            after_one + b.memory_bytes() + c.memory_bytes() + c.world_bytes()
        );
        // the shared world answers both sessions alike
        let ra = a.tick(0, vec![0.1, 0.5], vec![0.9, 0.5]).await.unwrap();
        let rb = b.tick(0, vec![0.1, 0.5], vec![0.9, 0.5]).await.unwrap();
        assert_eq!(ra.control, rb.control);
        let world = a.world().downgrade();
        for s in [a, b, c] {
            let id = s.id.clone();
            drop(s);
            drop(reg.close(&id, "test").unwrap());
        }
        assert!(!world.alive(), "the world goes with its last session");
        assert_eq!(reg.memory_bytes(), 0);
    }

    /// Sessions asking for an equal world at the same time wait for one build.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_requests_for_one_world_build_it_once() {
        let reg = registry();
        let asks: Vec<_> = (0..8)
            .map(|_| {
                let reg = reg.clone();
                tokio::spawn(async move { reg.create(plan(3, None)).await })
            })
            .collect();
        let mut ids = Vec::new();
        let mut sessions = Vec::new();
        for a in asks {
            let s = a.await.unwrap().unwrap();
            ids.push(s.world().id.clone());
            sessions.push(s);
        }
        ids.dedup();
        assert_eq!(ids.len(), 1, "{ids:?}");
        let own: u64 = sessions.iter().map(|s| s.memory_bytes()).sum();
        assert_eq!(reg.memory_bytes(), own + sessions[0].world_bytes());
    }
}

#[cfg(test)]
mod fields {
    use super::*;
    use crate::model::closed_loop::FieldMode;
    use crate::model::grid::Lattice;
    use crate::model::obstacles::{Obstacle, Obstacles};

    fn plan(field: FieldMode) -> SessionPlan {
        let lattice = Lattice::unit(2, 24).unwrap();
        let wall = Obstacle::cuboid(&[0.45, 0.0], &[0.55, 0.7]);
        let obstacles = Obstacles::new(&[0.0, 0.0], &[1.0, 1.0], vec![wall]).unwrap();
        let plant = Arc::new(crate::model::plant::LinearPlant::paper());
        let mut p = SessionPlan::prewired(lattice, plant, obstacles).unwrap();
        p.settings.field = field;
        p
    }

    fn registry(cache_bytes: u64) -> Arc<Registry> {
        let mut config = ServiceConfig::default();
        config.limits.max_field_cache_bytes = cache_bytes;
        super::tests::registry_with(config)
    }

    /// A target's field relaxed for one session serves another session of the same world: its
    /// first tick relaxes nothing and its control is the same; another target is relaxed anew.
    #[tokio::test]
    async fn a_target_relaxed_once_serves_every_session_of_its_world() {
        let reg = registry(256 << 20);
        let (q, t) = (vec![0.2, 0.3], vec![0.8, 0.3]);
        let a = reg.create(plan(FieldMode::Descent)).await.unwrap();
        let ra = a.tick(0, q.clone(), t.clone()).await.unwrap();
        assert!(
            ra.solve.iterations > 0 || ra.solve.solver == "screened",
            "{:?}",
            ra.solve
        );
        let b = reg.create(plan(FieldMode::Descent)).await.unwrap();
        assert_eq!(a.world().id, b.world().id);
        let rb = b.tick(0, q.clone(), t.clone()).await.unwrap();
        assert_eq!(rb.solve.iterations, 0, "{:?}", rb.solve);
        assert_eq!(ra.control, rb.control);
        assert_eq!(reg.fields.hits_and_misses().0, 1);
        let (n, bytes) = reg.fields.usage();
        assert_eq!(n, 1);
        assert!(bytes > 0);
        // another target: a field of its own
        let rc = b.tick(1, q.clone(), vec![0.8, 0.8]).await.unwrap();
        assert_eq!(reg.fields.usage().0, 2);
        assert_ne!(rc.control, rb.control);
        // the fields go with their world, and their memory with them
        for s in [a, b] {
            let id = s.id.clone();
            drop(s);
            drop(reg.close(&id, "test").unwrap());
        }
        assert_eq!(reg.fields.usage(), (0, 0));
        assert_eq!(reg.memory_bytes(), 0);
    }

    /// The cache keeps at most its bytes, the least recently used field leaving first.
    #[tokio::test]
    async fn the_least_recently_used_field_leaves_first() {
        // room for two fields of this world (a field and its path distances: 16 bytes a neuron)
        let reg = registry(2 * (16 * 576 + 400));
        let s = reg.create(plan(FieldMode::Descent)).await.unwrap();
        let q = vec![0.2, 0.3];
        let targets = [vec![0.8, 0.3], vec![0.8, 0.8], vec![0.2, 0.8]];
        for (i, t) in targets.iter().enumerate() {
            s.tick(i as u64, q.clone(), t.clone()).await.unwrap();
        }
        assert_eq!(reg.fields.usage().0, 2, "the first target's field left");
        let other = reg.create(plan(FieldMode::Descent)).await.unwrap();
        let (hits, misses) = reg.fields.hits_and_misses();
        let r = other.tick(0, q.clone(), targets[2].clone()).await.unwrap();
        assert_eq!(r.solve.iterations, 0);
        assert_eq!(reg.fields.hits_and_misses(), (hits + 1, misses));
        let r = other.tick(1, q.clone(), targets[0].clone()).await.unwrap();
        assert!(r.solve.iterations > 0 || r.solve.solver == "screened");
        assert_eq!(reg.fields.hits_and_misses(), (hits + 1, misses + 1));
    }
}

#[cfg(test)]
mod shared_under_churn {
    use super::*;
    use crate::model::closed_loop::FieldMode;
    use crate::model::grid::Lattice;
    use crate::model::obstacles::{Obstacle, Obstacles};

    fn plan(wall_top: f64) -> SessionPlan {
        let lattice = Lattice::unit(2, 20).unwrap();
        let wall = Obstacle::cuboid(&[0.45, 0.0], &[0.55, wall_top]);
        let obstacles = Obstacles::new(&[0.0, 0.0], &[1.0, 1.0], vec![wall]).unwrap();
        let plant = Arc::new(crate::model::plant::LinearPlant::paper());
        let mut p = SessionPlan::prewired(lattice, plant, obstacles).unwrap();
        p.settings.field = FieldMode::Descent;
        p
    }

    fn registry() -> Arc<Registry> {
        super::tests::registry_with(ServiceConfig::default())
    }

    /// Sessions of one shared world tick while others of it are closed and made again and move
    /// to other worlds and back: every reply equals the reply of a session of the same world on
    /// a registry of its own (nothing shared), state by state.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn shared_worlds_answer_alike_while_their_sessions_come_and_go() {
        let reg = registry();
        let alone = registry();
        let reference = alone.create(plan(0.7)).await.unwrap();
        let states: Vec<Vec<f64>> = (0..40)
            .map(|k| vec![0.1 + 0.02 * (k % 15) as f64, 0.1 + 0.021 * (k % 19) as f64])
            .collect();
        let targets = [vec![0.8, 0.2], vec![0.85, 0.75]];
        let mut want = Vec::new();
        for (k, q) in states.iter().enumerate() {
            let t = &targets[k % 2];
            let r = reference
                .tick(k as u64, q.clone(), t.clone())
                .await
                .unwrap();
            want.push(r.control);
        }
        let want = Arc::new(want);
        let stop = CancellationToken::new();
        // churn: sessions of the world closed and made again, one moved to another world and back
        let churn = {
            let (reg, stop) = (reg.clone(), stop.clone());
            tokio::spawn(async move {
                let mut rounds = 0;
                while !stop.is_cancelled() || rounds < 10 {
                    let s = reg.create(plan(0.7)).await.unwrap();
                    s.tick(0, vec![0.2, 0.2], vec![0.8, 0.2]).await.unwrap();
                    let (disc, obstacles) = (s.net.disc.clone(), Arc::new(plan(0.4).obstacles));
                    let other = reg
                        .world(&disc, &obstacles, None, s.field, &s.net.solver, s.net.relax)
                        .await
                        .unwrap()
                        .world;
                    s.set_world(other).await.unwrap();
                    s.tick(1, vec![0.2, 0.2], vec![0.8, 0.2]).await.unwrap();
                    let id = s.id.clone();
                    drop(s);
                    drop(reg.close(&id, "churn").unwrap());
                    rounds += 1;
                }
                rounds
            })
        };
        let tickers: Vec<_> = (0..3)
            .map(|_| {
                let (reg, states, want) = (reg.clone(), states.clone(), want.clone());
                tokio::spawn(async move {
                    let s = reg.create(plan(0.7)).await.unwrap();
                    for round in 0..5 {
                        for (k, q) in states.iter().enumerate() {
                            let t = targets_of(k);
                            let seq = (round * states.len() + k) as u64;
                            let r = s.tick(seq, q.clone(), t).await.unwrap();
                            assert_eq!(r.control, want[k], "round {round}, state {k}");
                        }
                    }
                })
            })
            .collect();
        fn targets_of(k: usize) -> Vec<f64> {
            [vec![0.8, 0.2], vec![0.85, 0.75]][k % 2].clone()
        }
        for t in tickers {
            t.await.unwrap();
        }
        stop.cancel();
        assert!(churn.await.unwrap() >= 10);
    }
}
