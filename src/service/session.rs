//! A session: its lattice, plant, current world (obstacles + free space), settings, command
//! connections and the handle to its layer pipeline (the three layer actors of
//! [`crate::layers`]), with the one entry point of a tick, [`Session::tick`].

use super::error::ServiceError;
use super::registry::Reservation;
use super::worlds::WorldKey;
use crate::layers::adaptation::{AdaptationHandle, Observed};
use crate::layers::commands::CommandCell;
use crate::layers::discretizing::{DiscretizingHandle, DiscretizingMsg, LentLayers};
use crate::layers::TickReply;
use crate::model::babbling::Network;
use crate::model::closed_loop::{free_space_stoppable, ControllerConfig, FieldMode, SpeedProfile};
use crate::model::coding::{Blob, CoarseCoder};
use crate::model::discretizing::Prepared;
use crate::model::freespace::FreeSpace;
use crate::model::grid::{Discretization, Lattice};
use crate::model::obstacles::Obstacles;
use crate::model::relax::Setup;
use crate::model::ModelError;
use crate::telemetry::hub::{Hub, TickRecord};
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Instant;
use tokio::sync::oneshot;
use tokio_util::sync::CancellationToken;

/// A session's current obstacles, free space and the per-layout work of its relaxation: one
/// world may be shared by every session whose built world would be equal
/// ([`super::worlds`]).
#[derive(Debug, Clone)]
pub struct World {
    /// Names the world (`SessionInfo.world_id`).
    pub id: Arc<str>,
    /// What it was built from, when it may be shared (`None`: a session's own).
    pub key: Option<Arc<WorldKey>>,
    /// Its fields in the server's cache, forgotten when the world goes.
    pub fields: Option<Arc<super::worlds::WorldFields>>,
    /// Obstacles.
    pub obstacles: Arc<Obstacles>,
    /// Free space.
    pub space: Arc<FreeSpace>,
    /// The relaxation's per-layout work, shared by every reader of this world.
    pub prepared: Arc<Prepared>,
    /// The bytes reserved for the per-layout work, given back when the last holder of this
    /// world goes.
    reserved: Arc<Mutex<Reservation>>,
}

/// A world held weakly (by the registry's index of worlds).
#[derive(Debug, Clone)]
pub struct WeakWorld {
    id: Arc<str>,
    key: Option<Arc<WorldKey>>,
    fields: Option<std::sync::Weak<super::worlds::WorldFields>>,
    obstacles: std::sync::Weak<Obstacles>,
    space: std::sync::Weak<FreeSpace>,
    prepared: std::sync::Weak<Prepared>,
    reserved: std::sync::Weak<Mutex<Reservation>>,
}

impl WeakWorld {
    /// The world, while someone holds it.
    pub fn upgrade(&self) -> Option<World> {
        let fields = match &self.fields {
            Some(f) => Some(f.upgrade()?),
            None => None,
        };
        Some(World {
            id: self.id.clone(),
            key: self.key.clone(),
            fields,
            obstacles: self.obstacles.upgrade()?,
            space: self.space.upgrade()?,
            prepared: self.prepared.upgrade()?,
            reserved: self.reserved.upgrade()?,
        })
    }

    /// True while someone holds the world.
    pub fn alive(&self) -> bool {
        self.reserved.strong_count() > 0
    }
}

impl World {
    /// Builds the free space of `obstacles` on `disc` (CPU: one pass over all neurons), with the
    /// library controller's default obstacle threshold, the world's `clearance` (state units;
    /// `None` = half a spacing) and the coverage of the session's `field`, and the per-layout
    /// work of `solver` for it. The work's memory is asked of `reserved` as it is sized (a
    /// factor's right after its symbolic analysis), and the build stops at its next check once
    /// `cancelled()` says so.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        (id, key): (Arc<str>, Option<Arc<WorldKey>>),
        disc: &Lattice,
        obstacles: Arc<Obstacles>,
        clearance: Option<f64>,
        field: FieldMode,
        solver: &str,
        cancelled: &dyn Fn() -> bool,
        reserved: Reservation,
    ) -> Result<Self, ServiceError> {
        let c = ControllerConfig::default();
        let stopped = || ServiceError::Model(ModelError::Cancelled("world build".into()));
        if cancelled() {
            return Err(stopped());
        }
        let threshold = c.obstacle_threshold;
        let space = free_space_stoppable(disc, &obstacles, threshold, clearance, field, cancelled)?;
        let reserved = Arc::new(Mutex::new(reserved));
        let grow = {
            let r = reserved.clone();
            move |bytes| r.lock().unwrap_or_else(|e| e.into_inner()).grow(bytes)
        };
        let later = grow.clone();
        let setup = Setup::new(cancelled, &grow);
        let prepared = Prepared::new(&space, disc.dim(), field, solver, &setup, Box::new(later))?;
        // what the set-up holds beyond what it asked for (work vectors, rounding of the estimates)
        let real = prepared.heap_bytes() as u64;
        let asked = reserved.lock().unwrap_or_else(|e| e.into_inner()).bytes();
        if real > asked {
            grow(real - asked).map_err(|why| ModelError::SetupMemory {
                solver: solver.into(),
                bytes: real,
                why,
            })?;
        }
        Ok(World {
            id,
            key,
            fields: None,
            obstacles,
            space: Arc::new(space),
            prepared: Arc::new(prepared),
            reserved,
        })
    }

    /// A handle that does not keep the world alive.
    pub fn downgrade(&self) -> WeakWorld {
        WeakWorld {
            id: self.id.clone(),
            key: self.key.clone(),
            fields: self.fields.as_ref().map(Arc::downgrade),
            obstacles: Arc::downgrade(&self.obstacles),
            space: Arc::downgrade(&self.space),
            prepared: Arc::downgrade(&self.prepared),
            reserved: Arc::downgrade(&self.reserved),
        }
    }

    /// Bytes reserved for the world's per-layout work.
    pub fn bytes(&self) -> u64 {
        self.reserved
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .bytes()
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

    /// Checks a start/target pair, including that they are connected in free space (else, when
    /// the world joins them through a passage the lattice of `field`'s coverage does not keep,
    /// says which).
    pub fn check_pair(
        &self,
        disc: &Lattice,
        coder: &CoarseCoder,
        field: FieldMode,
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
            let passage = crate::model::passage::diagnose(
                disc,
                &self.obstacles,
                field.coverage(),
                start,
                target,
            );
            if let Some(e) = passage {
                return Err(e);
            }
            return Err(ModelError::NoPath {
                start_what: start_what.into(),
                start_component: s.component,
                target_component: t.component,
            });
        }
        Ok(())
    }
}

/// One session.
pub struct Session {
    /// Its id.
    pub id: String,
    /// Its network (lattice, receptive fields, plant model, relaxation).
    pub net: Network,
    /// Tracked speed.
    pub speed: SpeedProfile,
    /// Reach tolerance.
    pub tolerance: f64,
    /// Which equilibrium the control follows.
    pub field: FieldMode,
    /// The world's clearance from obstacles (state units; `None` = half a spacing).
    pub clearance: Option<f64>,
    /// The plant's radius (state units; 0 = a point), in `clearance` already.
    pub radius: f64,
    /// Its membership of a fleet, left when the session closes.
    pub fleet: Option<Arc<super::fleets::FleetMember>>,
    /// The preset of the session's defaults (its wall guard, its default learning rule).
    pub preset: crate::model::preset::Preset,
    /// The shape of the world's occupancy grid, when it has one (UpdateWorld keeps it).
    pub grid_shape: Option<Vec<usize>>,
    /// The command connections in use (read by the control layer every tick).
    pub commands: Arc<CommandCell>,
    pub(crate) adapter: Option<AdaptationHandle>,
    pub(crate) world: RwLock<World>,
    pub(crate) pipeline: DiscretizingHandle,
    /// Cancelled when the session closes (a child of the server's token).
    pub cancel: CancellationToken,
    pub(crate) streams: AtomicU32,
    /// Learn jobs running on it (`limits.max_learn_jobs_per_session`).
    pub(crate) learn_jobs: Arc<AtomicU32>,
    pub(crate) last_used: AtomicU64,
    pub(crate) born: Instant,
    pub(crate) reservation: Reservation,
    /// The session's root span (telemetry): every tick's spans descend from it, so a trace file
    /// shows each session on its own track.
    pub span: tracing::Span,
    pub(crate) hub: Arc<Hub>,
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
    /// The smallest lattice spacing.
    pub fn h_min(&self) -> f64 {
        self.net
            .disc
            .spacing()
            .iter()
            .cloned()
            .fold(f64::INFINITY, f64::min)
    }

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

    /// Bytes reserved for this session's own state (its field and solver vectors, its tables;
    /// not its world, see [`Session::world_bytes`]).
    pub fn memory_bytes(&self) -> u64 {
        self.reservation.bytes()
    }

    /// Bytes reserved for the session's world (its free space, grid and prepared solver),
    /// shared with every session on the same world.
    pub fn world_bytes(&self) -> u64 {
        self.world().bytes()
    }

    /// Where the command connections in use come from (`"+adapting"` while online adaptation
    /// runs) and their version.
    pub fn commands_source(&self) -> (String, u64) {
        let (src, version) = self.commands.describe();
        if self.adapter.is_some() && !src.ends_with("+adapting") {
            (format!("{src}+adapting"), version)
        } else {
            (src, version)
        }
    }

    /// Movements learned from online so far.
    pub fn adapted_movements(&self) -> u64 {
        self.adapter
            .as_ref()
            .map_or(0, |a| a.stats().learned.load(Ordering::Relaxed))
    }

    /// Hands a movement observed while controlling to online adaptation (when the session
    /// adapts); never blocks. Movements that leave free space are not learned from.
    pub fn observe_movement(&self, before: &[f64], control: &[f64], after: &[f64], dt: f64) {
        let Some(a) = &self.adapter else { return };
        if !(dt > 0.0 && dt.is_finite()) || control.len() != self.net.plant.controls() {
            return;
        }
        let w = self.world();
        if w.check_point(&self.net.disc, "after", after).is_err()
            || w.check_point(&self.net.disc, "before", before).is_err()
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
            prepared: w.prepared,
        });
    }

    /// True when the session adapts its commands online.
    pub fn adapts(&self) -> bool {
        self.adapter.is_some()
    }

    /// Borrows the session's discretizing layer for a thread that runs the three stages of each
    /// tick itself ([`LentLayers`]); `None` when another borrower holds it.
    pub async fn lend_layers(&self) -> Option<LentLayers> {
        self.pipeline.lend().await
    }

    /// One tick through a lease of this session's layers, on the caller's thread: the same stages
    /// as [`Session::tick`], with the session's current world and the same telemetry.
    pub fn tick_lent(
        &self,
        lent: &mut LentLayers,
        seq: u64,
        state: Vec<f64>,
        target: Vec<f64>,
    ) -> Result<TickReply, ServiceError> {
        if self.cancel.is_cancelled() {
            return Err(ServiceError::SessionClosed(self.id.clone()));
        }
        let world = self.world();
        if lent.layer_mut().free_space().generation() != world.space.generation() {
            lent.layer_mut()
                .set_world(world.space, world.obstacles, Some(&world.prepared));
        }
        let t0 = Instant::now();
        let seen = self.hub.enabled().then(|| (state.clone(), target.clone()));
        let reply = lent.tick(seq, state, target, &tracing::Span::current())?;
        self.record(&reply, t0, seen.as_ref());
        Ok(reply)
    }

    fn record(&self, reply: &TickReply, t0: Instant, seen: Option<&(Vec<f64>, Vec<f64>)>) {
        let tick_ns = t0.elapsed().as_nanos().min(u64::MAX as u128) as u64;
        crate::telemetry::metrics::record_tick(
            &reply.timings_ns,
            tick_ns,
            reply.solve.solver,
            reply.solve.iterations,
        );
        if let Some((state, target)) = seen {
            self.hub.record(TickRecord {
                session: &self.id,
                seq: reply.seq,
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
            _ = self.cancel.cancelled() => return Err(closed()),
        };
        let reply = r?;
        self.record(&reply, t0, seen.as_ref());
        Ok(reply)
    }

    /// Replaces the obstacles (same lattice); ticks sent after this returns use them.
    pub async fn set_world(&self, world: World) -> Result<(), ServiceError> {
        let (done, rx) = oneshot::channel();
        *self.world.write().expect("world lock") = world.clone();
        self.pipeline
            .send(DiscretizingMsg::SetWorld {
                space: world.space,
                obstacles: world.obstacles,
                prepared: world.prepared,
                done,
            })
            .await?;
        tokio::select! {
            _ = rx => Ok(()),
            _ = self.cancel.cancelled() => Err(ServiceError::SessionClosed(self.id.clone())),
        }
    }
}
