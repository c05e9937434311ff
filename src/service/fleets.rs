//! Fleets: sessions that name the same `ControllerSpec.fleet` and see each other as moving
//! obstacles ([`crate::model::fleet`]).
//!
//! A fleet is its members' latest states behind one lock, held only to record a state and copy
//! the members near it. A member's state is the state of its latest tick on any RPC (the discretizing layer
//! records it), and it stays an obstacle until its session closes; the fleet goes when its last
//! member does. Every member is on the world the fleet was made with (the same `world_id`).

use super::error::ServiceError;
use crate::model::fleet::{FleetView, Member, Near, Seen};
use dashmap::DashMap;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, Weak};

/// The fleets of a server.
#[derive(Debug, Default)]
pub struct Fleets {
    fleets: DashMap<String, Weak<Fleet>>,
}

/// One fleet: the world its members share and their latest states.
#[derive(Debug)]
struct Fleet {
    name: String,
    world_id: String,
    inner: Mutex<Inner>,
}

#[derive(Debug, Default)]
struct Inner {
    /// By join order.
    members: BTreeMap<u64, Record>,
    next: u64,
}

#[derive(Debug, Clone, Default)]
struct Record {
    radius: f64,
    session: String,
    state: Option<Vec<f64>>,
    /// The longest step between two of its ticks.
    step: f64,
}

/// One session's membership: its view of the fleet (for its discretizing layer), left when the
/// session closes (or when this is dropped).
#[derive(Debug)]
pub struct FleetMember {
    fleet: Arc<Fleet>,
    order: u64,
}

impl Fleets {
    /// Joins `session` (on world `world_id`, a plant of `radius`) to the fleet `name`, made when
    /// no session is in it; FAILED_PRECONDITION when the fleet's world is another.
    pub fn join(
        &self,
        name: &str,
        world_id: &str,
        session: &str,
        radius: f64,
    ) -> Result<Arc<FleetMember>, ServiceError> {
        // the entry's lock keeps a fleet from being made twice at once
        let mut entry = self.fleets.entry(name.to_string()).or_default();
        let fleet = match entry.upgrade() {
            Some(f) => f,
            None => {
                let f = Arc::new(Fleet {
                    name: name.to_string(),
                    world_id: world_id.to_string(),
                    inner: Mutex::default(),
                });
                *entry = Arc::downgrade(&f);
                f
            }
        };
        drop(entry);
        if fleet.world_id != world_id {
            return Err(ServiceError::FleetWorld(format!(
                "fleet {name:?} is on world {:?}, this session's would be {world_id:?}: a fleet's \
                 members need equal worlds (the same map, lattice, clearance + radius, field, \
                 solver and relaxation settings; world_ref names the fleet's)",
                fleet.world_id
            )));
        }
        let mut inner = fleet.lock();
        let order = inner.next;
        inner.next += 1;
        inner.members.insert(
            order,
            Record {
                radius,
                session: session.to_string(),
                ..Record::default()
            },
        );
        drop(inner);
        // forget fleets nobody is in
        self.fleets.retain(|_, f| f.strong_count() > 0);
        Ok(Arc::new(FleetMember { fleet, order }))
    }

    /// The members of fleet `name` (session ids in join order), for diagnostics and tests.
    pub fn members(&self, name: &str) -> Vec<String> {
        self.fleets
            .get(name)
            .and_then(|f| f.upgrade())
            .map(|f| {
                f.lock()
                    .members
                    .values()
                    .map(|r| r.session.clone())
                    .collect()
            })
            .unwrap_or_default()
    }
}

impl Fleet {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl FleetMember {
    /// The fleet's name.
    pub fn fleet(&self) -> &str {
        &self.fleet.name
    }

    /// Leaves the fleet: the others stop seeing this member (idempotent).
    pub fn leave(&self) {
        self.fleet.lock().members.remove(&self.order);
    }
}

impl Drop for FleetMember {
    fn drop(&mut self) {
        self.leave();
    }
}

impl FleetView for FleetMember {
    fn observe(&self, state: &[f64], near: Near<'_>) -> Seen {
        let mut inner = self.fleet.lock();
        // a member that has left records nothing (a tick still running as its session closed)
        let Some(me) = inner.members.get_mut(&self.order) else {
            return Seen::default();
        };
        if let Some(prev) = &me.state {
            let step = crate::model::grid::dist(state, prev);
            if step.is_finite() {
                me.step = me.step.max(step);
            }
        }
        me.state = Some(state.to_vec());
        let own = me.step;
        let others = inner
            .members
            .iter()
            .filter(|(&k, _)| k != self.order)
            .filter_map(|(_, r)| {
                let c = r.state.as_ref()?;
                near(own, c, r.radius, r.step).then(|| Member {
                    centre: c.clone(),
                    radius: r.radius,
                    step: r.step,
                })
            })
            .collect();
        Seen { step: own, others }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all(_: f64, _: &[f64], _: f64, _: f64) -> bool {
        true
    }

    #[test]
    fn members_see_each_others_latest_states_until_they_leave() {
        let fleets = Fleets::default();
        let a = fleets.join("f", "w1", "a", 0.5).unwrap();
        let b = fleets.join("f", "w1", "b", 0.25).unwrap();
        // b has not ticked: a sees nobody
        assert!(a.observe(&[1.0, 1.0], &all).others.is_empty());
        let seen = b.observe(&[3.0, 1.0], &all);
        assert_eq!(seen.others.len(), 1);
        let m = &seen.others[0];
        assert_eq!(
            (m.centre.clone(), m.radius, m.step),
            (vec![1.0, 1.0], 0.5, 0.0)
        );
        // a moves: its longest step follows, and stays when it stops
        a.observe(&[1.0, 2.0], &all);
        let m = b.observe(&[3.0, 1.0], &all).others[0].clone();
        assert_eq!((m.centre, m.step), (vec![1.0, 2.0], 1.0));
        let seen = a.observe(&[1.0, 2.5], &all);
        assert_eq!(seen.step, 1.0);
        assert_eq!(b.observe(&[3.0, 1.0], &all).others[0].step, 1.0);
        assert_eq!(fleets.members("f"), vec!["a".to_string(), "b".to_string()]);
        a.leave();
        assert!(b.observe(&[3.0, 1.0], &all).others.is_empty());
        // a tick of a member that has left records nothing
        assert_eq!(a.observe(&[0.0, 0.0], &all), Seen::default());
        assert!(b.observe(&[3.0, 1.0], &all).others.is_empty());
    }

    #[test]
    fn a_fleet_has_one_world_and_goes_with_its_last_member() {
        let fleets = Fleets::default();
        let a = fleets.join("f", "w1", "a", 0.5).unwrap();
        let e = fleets.join("f", "w2", "b", 0.5).unwrap_err();
        assert!(matches!(e, ServiceError::FleetWorld(_)), "{e:?}");
        assert!(e.to_string().contains("w1"));
        // other fleets are other worlds' business
        let _c = fleets.join("g", "w2", "c", 0.5).unwrap();
        drop(a);
        assert!(fleets.members("f").is_empty());
        // with nobody in it, the name makes a new fleet on the next world
        let _d = fleets.join("f", "w2", "d", 0.5).unwrap();
        assert_eq!(fleets.members("f"), vec!["d".to_string()]);
    }

    #[test]
    fn the_filter_sees_the_own_step_and_the_others_discs() {
        let fleets = Fleets::default();
        let a = fleets.join("f", "w", "a", 0.5).unwrap();
        let b = fleets.join("f", "w", "b", 0.5).unwrap();
        a.observe(&[0.0, 0.0], &all);
        b.observe(&[10.0, 0.0], &all);
        b.observe(&[10.0, 2.0], &all);
        let near = |own: f64, c: &[f64], r: f64, s: f64| {
            assert_eq!((own, r, s), (0.0, 0.5, 2.0));
            c[0] < 5.0
        };
        assert!(a.observe(&[0.0, 0.0], &near).others.is_empty());
    }
}
