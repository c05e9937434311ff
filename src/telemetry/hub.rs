//! What the dashboard shows, collected from the ticks as they happen: cumulative per-layer times
//! and tick counts (the page takes differences between samples), and per session the recent
//! plant path and the target.
//!
//! A [`Hub`] belongs to one server's registry. It is disabled (recording returns at once) unless
//! the dashboard is on.

use serde::Serialize;
use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;
use std::time::Instant;

/// Cumulative counters since the server started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Totals {
    /// Ticks answered.
    pub ticks: u64,
    /// Nanoseconds spent in the discretizing, interneuron and control layers.
    pub layer_ns: [u64; 3],
    /// Nanoseconds of whole server-side ticks (queues included).
    pub tick_ns: u64,
    /// Relaxation iterations.
    pub iterations: u64,
    /// Seconds since the hub was created.
    pub uptime_s: f64,
}

/// One session as the dashboard sees it.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Track {
    /// Ticks of this session.
    pub ticks: u64,
    /// Last sequence number.
    pub seq: u64,
    /// Recent plant states, oldest first.
    pub path: VecDeque<Vec<f64>>,
    /// The current target.
    pub target: Vec<f64>,
    /// The last tick's layer times (ns).
    pub last_layer_ns: [u64; 3],
    /// The last tick's solver and iterations.
    pub solver: String,
    /// The last tick's relaxation iterations.
    pub iterations: usize,
    /// The last tick's distance to the target.
    pub distance: f64,
}

#[derive(Default)]
struct State {
    totals: Totals,
    sessions: HashMap<String, Track>,
}

/// The dashboard's view of one server.
pub struct Hub {
    enabled: bool,
    path_points: usize,
    born: Instant,
    state: Mutex<State>,
}

/// What one tick contributes.
#[derive(Debug, Clone, Copy)]
pub struct TickRecord<'a> {
    /// Session id.
    pub session: &'a str,
    /// Sequence number.
    pub seq: u64,
    /// The plant state of the tick.
    pub state: &'a [f64],
    /// The target of the tick.
    pub target: &'a [f64],
    /// Layer times (ns).
    pub layer_ns: [u64; 3],
    /// Server-side tick time (ns).
    pub tick_ns: u64,
    /// Solver.
    pub solver: &'a str,
    /// Iterations.
    pub iterations: usize,
    /// Distance to target.
    pub distance: f64,
}

impl Hub {
    /// A hub; `enabled = false` makes [`Hub::record`] a no-op.
    pub fn new(enabled: bool, path_points: usize) -> Self {
        Hub {
            enabled,
            path_points: path_points.max(2),
            born: Instant::now(),
            state: Mutex::new(State::default()),
        }
    }

    /// True when ticks are recorded.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Records one tick.
    pub fn record(&self, r: TickRecord<'_>) {
        if !self.enabled {
            return;
        }
        let mut st = self.state.lock().expect("hub lock");
        let t = &mut st.totals;
        t.ticks += 1;
        for k in 0..3 {
            t.layer_ns[k] += r.layer_ns[k];
        }
        t.tick_ns += r.tick_ns;
        t.iterations += r.iterations as u64;
        // a tick that lands after its session closed must not bring the track back: only
        // sessions opened by [`Hub::open`] and not yet removed are tracked
        let Some(track) = st.sessions.get_mut(r.session) else {
            return;
        };
        track.ticks += 1;
        track.seq = r.seq;
        if track.target != r.target {
            track.target = r.target.to_vec();
        }
        if track.path.len() >= self.path_points {
            track.path.pop_front();
        }
        track.path.push_back(r.state.to_vec());
        track.last_layer_ns = r.layer_ns;
        if track.solver != r.solver {
            track.solver = r.solver.to_string();
        }
        track.iterations = r.iterations;
        track.distance = r.distance;
    }

    /// Starts tracking a new session (before its first tick).
    pub fn open(&self, session: &str) {
        if self.enabled {
            self.state
                .lock()
                .expect("hub lock")
                .sessions
                .insert(session.to_string(), Track::default());
        }
    }

    /// Forgets a closed session.
    pub fn remove(&self, session: &str) {
        if self.enabled {
            self.state
                .lock()
                .expect("hub lock")
                .sessions
                .remove(session);
        }
    }

    /// The cumulative counters now.
    pub fn totals(&self) -> Totals {
        let mut t = self.state.lock().expect("hub lock").totals;
        t.uptime_s = self.born.elapsed().as_secs_f64();
        t
    }

    /// A copy of one session's track.
    pub fn track(&self, session: &str) -> Option<Track> {
        self.state
            .lock()
            .expect("hub lock")
            .sessions
            .get(session)
            .cloned()
    }

    /// Sessions with at least one tick, by id.
    pub fn sessions(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .state
            .lock()
            .expect("hub lock")
            .sessions
            .keys()
            .cloned()
            .collect();
        v.sort();
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick(session: &str, seq: u64) -> TickRecord<'_> {
        TickRecord {
            session,
            seq,
            state: &[1.0, 2.0],
            target: &[0.0, 0.0],
            layer_ns: [1, 2, 3],
            tick_ns: 10,
            solver: "cg",
            iterations: 4,
            distance: 2.0,
        }
    }

    #[test]
    fn a_tick_after_its_session_closed_does_not_bring_the_track_back() {
        let hub = Hub::new(true, 3);
        hub.open("a");
        for seq in 0..5 {
            hub.record(tick("a", seq));
        }
        let t = hub.track("a").expect("tracked");
        assert_eq!((t.ticks, t.seq, t.path.len()), (5, 4, 3));
        hub.remove("a");
        // a tick in flight when the session closed, and one of a session never opened
        hub.record(tick("a", 5));
        hub.record(tick("b", 0));
        assert!(hub.sessions().is_empty());
        assert_eq!(hub.totals().ticks, 7);
        // disabled: nothing is tracked or counted
        let off = Hub::new(false, 3);
        off.open("a");
        off.record(tick("a", 0));
        assert!(off.sessions().is_empty() && off.totals().ticks == 0);
    }
}
