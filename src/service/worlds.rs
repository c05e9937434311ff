//! Shared worlds: sessions whose built worlds would be equal share one — its obstacles, free
//! space and prepared solver — found by a key of everything the build depends on.
//!
//! The key is made of the *resolved* inputs of [`World::build`](super::session::World::build):
//! the lattice, the obstacles, the clearance as the widening along each axis it resolves to, the
//! obstacle threshold, the field (its coverage and its set-up), the solver and the relaxation
//! settings. Equal requests whose defaults differ by preset resolve to different keys where the
//! built worlds differ, and to one where they do not. A key's hash finds the candidate; the whole
//! key is compared before a world is shared, so a hash collision builds a world of its own.
//!
//! The registry holds its worlds weakly: a world lives while a session (or a job, a field) holds
//! it, and goes, with its memory reservation, when the last holder lets it go.

use super::error::ServiceError;
use super::registry::Reservation;
use super::session::World;
use crate::model::closed_loop::FieldMode;
use crate::model::discretizing::{FieldKey, TargetField, TargetFields};
use crate::model::grid::{Discretization, Lattice};
use crate::model::obstacles::{Obstacle, Obstacles};
use crate::model::relax::RelaxOptions;
use dashmap::DashMap;
use std::collections::{BTreeMap, HashMap};
use std::hash::{Hash, Hasher};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Everything a built world depends on.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldKey {
    hash: u64,
    lower: Vec<f64>,
    upper: Vec<f64>,
    cells: Vec<usize>,
    obstacles: Arc<Obstacles>,
    /// The clearance resolved: the widening along each axis, state units.
    widen: Vec<f64>,
    threshold: f64,
    field: FieldMode,
    solver: String,
    relax: RelaxOptions,
}

/// The inputs of a world's build, resolved.
#[derive(Debug, Clone, Copy)]
pub struct WorldInputs<'a> {
    /// The lattice.
    pub lattice: &'a Lattice,
    /// The obstacles.
    pub obstacles: &'a Arc<Obstacles>,
    /// The clearance as requested (`None` = half a spacing along each axis).
    pub clearance: Option<f64>,
    /// The obstacle threshold of the build.
    pub threshold: f64,
    /// The field.
    pub field: FieldMode,
    /// The solver's name.
    pub solver: &'a str,
    /// The relaxation settings.
    pub relax: RelaxOptions,
}

impl WorldKey {
    /// The key of a build from `inputs`.
    pub fn of(inputs: WorldInputs<'_>) -> Self {
        let l = inputs.lattice;
        let widen = match inputs.clearance {
            None => l.spacing().iter().map(|h| 0.5 * h).collect(),
            Some(c) => vec![c; l.dim()],
        };
        let mut key = WorldKey {
            hash: 0,
            lower: l.lower().to_vec(),
            upper: l.upper().to_vec(),
            cells: l.cells().to_vec(),
            obstacles: inputs.obstacles.clone(),
            widen,
            threshold: inputs.threshold,
            field: inputs.field,
            solver: inputs.solver.to_string(),
            relax: inputs.relax,
        };
        key.hash = key.fingerprint();
        key
    }

    /// The key's hash.
    pub fn hash(&self) -> u64 {
        self.hash
    }

    fn fingerprint(&self) -> u64 {
        // a fixed-key SipHash: the same within the process, which is all the ids need
        let mut h = std::hash::DefaultHasher::new();
        let floats = |h: &mut std::hash::DefaultHasher, v: &[f64]| {
            v.len().hash(h);
            for x in v {
                x.to_bits().hash(h);
            }
        };
        floats(&mut h, &self.lower);
        floats(&mut h, &self.upper);
        self.cells.hash(&mut h);
        floats(&mut h, &self.widen);
        self.threshold.to_bits().hash(&mut h);
        self.field.name().hash(&mut h);
        self.solver.hash(&mut h);
        self.relax.tolerance.to_bits().hash(&mut h);
        self.relax.max_iterations.hash(&mut h);
        self.relax.max_work.hash(&mut h);
        floats(&mut h, self.obstacles.lower());
        floats(&mut h, self.obstacles.upper());
        for o in self.obstacles.items() {
            match o {
                Obstacle::Box { lower, upper } => {
                    0u8.hash(&mut h);
                    floats(&mut h, lower);
                    floats(&mut h, upper);
                }
                Obstacle::Ball { center, radius } => {
                    1u8.hash(&mut h);
                    floats(&mut h, center);
                    radius.to_bits().hash(&mut h);
                }
                Obstacle::Grid(g) => {
                    2u8.hash(&mut h);
                    g.shape().hash(&mut h);
                    g.occupied().hash(&mut h);
                }
            }
        }
        h.finish()
    }
}

/// A world the registry knows, held weakly.
#[derive(Debug, Default)]
struct Slot {
    world: Option<super::session::WeakWorld>,
}

/// The server's worlds, by key (for sharing) and by id.
#[derive(Debug, Default)]
pub struct Worlds {
    /// One lock per key: a build of a world holds it, so sessions asking for an equal world at
    /// the same time wait for that one build instead of making their own.
    by_key: DashMap<u64, Arc<tokio::sync::Mutex<Slot>>>,
    by_id: DashMap<Arc<str>, super::session::WeakWorld>,
    next: AtomicU64,
    made: AtomicU64,
}

/// What [`Worlds::get_or_build`] found.
#[derive(Debug)]
pub struct Found {
    /// The world.
    pub world: World,
    /// Whether it was built for this request (else shared).
    pub built: bool,
}

impl Worlds {
    /// A new world id, distinct from every other in this server.
    pub fn new_id(&self, hash: u64) -> Arc<str> {
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        format!("w{n}-{:012x}", hash & 0xffff_ffff_ffff).into()
    }

    /// The live world of `key`, or the one `build` makes (given a fresh id) when there is none;
    /// while one request builds a key's world, others asking for it wait for that build.
    pub async fn get_or_build<F, Fut>(&self, key: WorldKey, build: F) -> Result<Found, ServiceError>
    where
        F: FnOnce(Arc<str>, Arc<WorldKey>) -> Fut,
        Fut: std::future::Future<Output = Result<World, ServiceError>>,
    {
        let key = Arc::new(key);
        let slot = self.by_key.entry(key.hash).or_default().clone();
        let mut slot = slot.lock().await;
        let live = slot.world.as_ref().and_then(|w| w.upgrade());
        match live {
            Some(w) if w.key.as_deref() == Some(&*key) => {
                return Ok(Found {
                    world: w,
                    built: false,
                })
            }
            // the same hash, another world: a world of its own, not shared
            Some(_) => {
                let world = build(self.new_id(key.hash), key).await?;
                self.register(&world);
                return Ok(Found { world, built: true });
            }
            None => {}
        }
        let world = build(self.new_id(key.hash), key).await?;
        slot.world = Some(world.downgrade());
        self.register(&world);
        Ok(Found { world, built: true })
    }

    /// Makes `world` findable by its id (a world built for one session, by UpdateWorld).
    pub fn register(&self, world: &World) {
        self.made.fetch_add(1, Ordering::Relaxed);
        self.by_id.insert(world.id.clone(), world.downgrade());
        // forget the worlds nobody holds any more, now and then
        if self.made.load(Ordering::Relaxed) % 64 == 0 {
            self.sweep();
        }
    }

    /// The live world called `id`.
    pub fn get(&self, id: &str) -> Option<World> {
        self.by_id.get(id).and_then(|w| w.upgrade())
    }

    /// Forgets the worlds nobody holds.
    pub fn sweep(&self) {
        self.by_id.retain(|_, w| w.alive());
        self.by_key.retain(|_, slot| match slot.try_lock() {
            Ok(s) => s.world.as_ref().is_some_and(|w| w.alive()),
            // a build holds it
            Err(_) => true,
        });
    }
}

/// The fields relaxed for a target, shared by the layers of a world that code it alike: a
/// cache of at most `max` bytes (`limits.max_field_cache_bytes`), its bytes counted against
/// `limits.max_total_memory_bytes` (a field the limit has no room for is not kept), the least
/// recently used evicted first.
pub struct FieldCache {
    max: u64,
    state: Mutex<Lru>,
}

#[derive(Default)]
struct Lru {
    fields: HashMap<FieldKey, (Arc<TargetField>, u64, u64)>,
    /// Stamp of last use → key.
    order: BTreeMap<u64, FieldKey>,
    next: u64,
    reserved: Option<Reservation>,
    hits: u64,
    misses: u64,
}

impl std::fmt::Debug for FieldCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (n, bytes) = self.usage();
        f.debug_struct("FieldCache")
            .field("fields", &n)
            .field("bytes", &bytes)
            .field("max", &self.max)
            .finish()
    }
}

impl FieldCache {
    /// A cache of at most `max` bytes, counted in `reserved`.
    pub fn new(max: u64, reserved: Reservation) -> Self {
        FieldCache {
            max,
            state: Mutex::new(Lru {
                reserved: Some(reserved),
                ..Default::default()
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Lru> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Fields held and their bytes.
    pub fn usage(&self) -> (usize, u64) {
        let s = self.lock();
        (s.fields.len(), s.reserved.as_ref().map_or(0, |r| r.bytes()))
    }

    /// Lookups that found a field, and that did not.
    pub fn hits_and_misses(&self) -> (u64, u64) {
        let s = self.lock();
        (s.hits, s.misses)
    }
}

impl FieldCache {
    /// Forgets the fields of the layout `generation` (its world has gone).
    pub fn forget(&self, generation: u64) {
        let mut s = self.lock();
        let gone: Vec<FieldKey> = s
            .fields
            .keys()
            .filter(|k| k.generation() == generation)
            .cloned()
            .collect();
        for k in gone {
            if let Some((_, stamp, b)) = s.fields.remove(&k) {
                s.order.remove(&stamp);
                if let Some(r) = s.reserved.as_mut() {
                    r.shrink(b);
                }
            }
        }
    }
}

/// Held by a world: when the world goes, its fields leave the cache.
#[derive(Debug)]
pub struct WorldFields {
    cache: Arc<FieldCache>,
    generation: u64,
}

impl WorldFields {
    /// The fields of layout `generation` in `cache`.
    pub fn new(cache: Arc<FieldCache>, generation: u64) -> Self {
        WorldFields { cache, generation }
    }
}

impl Drop for WorldFields {
    fn drop(&mut self) {
        self.cache.forget(self.generation);
    }
}

impl TargetFields for FieldCache {
    fn get(&self, key: &FieldKey) -> Option<Arc<TargetField>> {
        let mut s = self.lock();
        let stamp = s.next;
        let Some((field, used, _)) = s.fields.get_mut(key) else {
            s.misses += 1;
            return None;
        };
        let (field, old) = (field.clone(), std::mem::replace(used, stamp));
        s.next += 1;
        s.hits += 1;
        if let Some(k) = s.order.remove(&old) {
            s.order.insert(stamp, k);
        }
        Some(field)
    }

    fn put(&self, key: FieldKey, field: Arc<TargetField>) {
        let bytes = (field.heap_bytes() + key.heap_bytes()) as u64;
        if bytes > self.max {
            return;
        }
        let mut s = self.lock();
        if s.fields.contains_key(&key) {
            return;
        }
        // the least recently used go until it fits
        let mut held = s.reserved.as_ref().map_or(0, |r| r.bytes());
        while held + bytes > self.max {
            let Some((_, k)) = s.order.pop_first() else {
                break;
            };
            if let Some((_, _, b)) = s.fields.remove(&k) {
                if let Some(r) = s.reserved.as_mut() {
                    r.shrink(b);
                }
                held = held.saturating_sub(b);
            }
        }
        let Some(r) = s.reserved.as_mut() else {
            return;
        };
        if r.grow(bytes).is_err() {
            // the server's memory limit has no room for it: not kept
            r.shrink(bytes);
            return;
        }
        let stamp = s.next;
        s.next += 1;
        s.order.insert(stamp, key.clone());
        s.fields.insert(key, (field, stamp, bytes));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(clearance: Option<f64>, obstacles: &Arc<Obstacles>, field: FieldMode) -> WorldKey {
        let lattice = Lattice::unit(2, 8).unwrap();
        WorldKey::of(WorldInputs {
            lattice: &lattice,
            obstacles,
            clearance,
            threshold: 0.0,
            field,
            solver: "auto",
            relax: RelaxOptions::default(),
        })
    }

    #[test]
    fn the_key_tells_apart_what_the_build_depends_on() {
        let lattice = Lattice::unit(2, 8).unwrap();
        let none = Arc::new(Obstacles::none(&lattice));
        let boxed = Arc::new(
            Obstacles::new(
                &[0.0, 0.0],
                &[1.0, 1.0],
                vec![Obstacle::cuboid(&[0.4, 0.4], &[0.6, 0.6])],
            )
            .unwrap(),
        );
        let a = key(None, &none, FieldMode::Dipole);
        // equal inputs, made apart: equal keys, equal hashes
        assert_eq!(a, key(None, &Arc::new((*none).clone()), FieldMode::Dipole));
        assert_eq!(a.hash(), key(None, &none, FieldMode::Dipole).hash());
        // the default clearance is half a spacing: the same world as asking for it
        let half = 0.5 * lattice.spacing()[0];
        let explicit = key(Some(half), &none, FieldMode::Dipole);
        assert_eq!(a, explicit, "{a:?} vs {explicit:?}");
        for other in [
            key(Some(0.0), &none, FieldMode::Dipole),
            key(None, &boxed, FieldMode::Dipole),
            key(None, &none, FieldMode::Descent),
        ] {
            assert_ne!(a, other);
            assert_ne!(a.hash(), other.hash());
        }
    }
}
