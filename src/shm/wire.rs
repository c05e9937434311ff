//! What goes over shared memory: the fixed-size payloads, the service names derived from a plant's
//! name, and the one place where both sides open those services (so their settings always match).

use super::error::ShmError;
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use serde::Serialize;
use std::time::Duration;

/// Largest state dimension a shared-memory plant can have.
pub const MAX_DIM: usize = 8;
/// Largest control dimension a shared-memory plant can have.
pub const MAX_CONTROLS: usize = 16;
/// Longest plant name (the service names add a prefix and a suffix to it).
pub const MAX_NAME_LEN: usize = 64;

/// A plant process's default interval between heartbeats while nothing else is published.
pub const DEFAULT_HEARTBEAT: Duration = Duration::from_millis(10);
/// A plant process's default silence of the controller after which it holds still.
pub const DEFAULT_CONTROLLER_TIMEOUT: Duration = Duration::from_millis(250);

/// Event id on `…/to_plant`: a control vector was published.
pub const EVENT_CONTROL: usize = 1;
/// Event id on `…/to_plant`: a raw ping was published (bench only).
pub const EVENT_PING: usize = 2;
/// Event id on `…/from_plant`: a plant state was published.
pub const EVENT_STATE: usize = 1;
/// Event id on `…/from_plant`: a raw pong was published (bench only).
pub const EVENT_PONG: usize = 2;

/// Status bits of a [`PlantState`].
pub mod status {
    /// A repeat of the last state (heartbeat while waiting for a control); answer it only if its
    /// sequence number has not been answered yet.
    pub const HEARTBEAT: u32 = 1;
    /// The controller has been silent past the plant's timeout: the plant applies zero control.
    pub const HOLDING: u32 = 2;
    /// The plant process is about to exit (step budget spent, reached, or a termination signal).
    pub const STOPPING: u32 = 4;
}

/// Flag bits of a [`ControlMsg`].
pub mod flags {
    /// The controller considers the target reached (the control is zero).
    pub const REACHED: u32 = 1;
    /// A reset, not a control: the payload's first `dim` entries (the plant's state dimension)
    /// are a state the simulator jumps to; it publishes that state as its next step without
    /// integrating. Babbling against a simulator uses it to sample states over the whole box.
    pub const RESET: u32 = 2;
}

/// The plant's state as published by the plant process (112 bytes).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("neuropilot.shm.PlantState.v1")]
#[repr(C)]
pub struct PlantState {
    /// Step number: 0 for the start, +1 per integration step (heartbeats repeat it).
    pub seq: u64,
    /// CLOCK_MONOTONIC at publication, nanoseconds (comparable across processes on one machine).
    pub timestamp_ns: u64,
    /// Simulated time (seconds) of the state.
    pub time: f64,
    /// The plant's own measure of the previous step's round trip: from publishing state `seq - 1`
    /// to receiving the control that answered it, nanoseconds (0 when there was none).
    pub round_trip_ns: u64,
    /// Process id of the plant process.
    pub pid: u32,
    /// State dimension n (≤ [`MAX_DIM`]).
    pub dim: u32,
    /// Control dimension m the plant expects (≤ [`MAX_CONTROLS`]).
    pub controls: u32,
    /// Bits of [`status`].
    pub status: u32,
    /// The state; entries past `dim` are zero.
    pub state: [f64; MAX_DIM],
}

impl PlantState {
    /// An all-zero state (also the raw ping payload of the bench).
    pub const ZERO: PlantState = PlantState {
        seq: 0,
        timestamp_ns: 0,
        time: 0.0,
        round_trip_ns: 0,
        pid: 0,
        dim: 0,
        controls: 0,
        status: 0,
        state: [0.0; MAX_DIM],
    };

    /// The first `dim` entries.
    pub fn state(&self) -> &[f64] {
        &self.state[..(self.dim as usize).min(MAX_DIM)]
    }

    /// True when the status has `bit`.
    pub fn has(&self, bit: u32) -> bool {
        self.status & bit != 0
    }
}

/// A control vector answering one plant state (160 bytes).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("neuropilot.shm.ControlMsg.v1")]
#[repr(C)]
pub struct ControlMsg {
    /// The `seq` of the state this control answers.
    pub seq: u64,
    /// CLOCK_MONOTONIC at publication, nanoseconds.
    pub timestamp_ns: u64,
    /// Time the controller spent computing it, nanoseconds (0 when unknown).
    pub tick_ns: u64,
    /// Control dimension m (≤ [`MAX_CONTROLS`]).
    pub dim: u32,
    /// Bits of [`flags`].
    pub flags: u32,
    /// The control; entries past `dim` are zero.
    pub control: [f64; MAX_CONTROLS],
}

impl ControlMsg {
    /// An all-zero message.
    pub const ZERO: ControlMsg = ControlMsg {
        seq: 0,
        timestamp_ns: 0,
        tick_ns: 0,
        dim: 0,
        flags: 0,
        control: [0.0; MAX_CONTROLS],
    };

    /// A control message answering `seq` (checked: dimension and finiteness).
    pub fn new(seq: u64, control: &[f64], flags: u32, tick_ns: u64) -> Result<Self, ShmError> {
        if control.len() > MAX_CONTROLS {
            return Err(ShmError::Dimension {
                what: "control".into(),
                max: MAX_CONTROLS,
                got: control.len(),
            });
        }
        if control.iter().any(|u| !u.is_finite()) {
            return Err(ShmError::Invalid {
                what: "control".into(),
                reason: format!("{control:?} has a non-finite entry"),
            });
        }
        let mut c = [0.0; MAX_CONTROLS];
        c[..control.len()].copy_from_slice(control);
        Ok(ControlMsg {
            seq,
            timestamp_ns: monotonic_ns(),
            tick_ns,
            dim: control.len() as u32,
            flags,
            control: c,
        })
    }

    /// The first `dim` entries.
    pub fn control(&self) -> &[f64] {
        &self.control[..(self.dim as usize).min(MAX_CONTROLS)]
    }
}

/// CLOCK_MONOTONIC in nanoseconds: the same clock in every process on the machine.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Checks a plant name: 1 to [`MAX_NAME_LEN`] characters out of `A-Z a-z 0-9 _ - .`, not starting
/// with `.` or `-`. These characters are safe in iceoryx2 service and node names and in file names.
pub fn validate_name(name: &str) -> Result<(), ShmError> {
    let bad = |reason: String| {
        Err(ShmError::InvalidName {
            name: name.to_string(),
            reason,
        })
    };
    if name.is_empty() {
        return bad("empty".into());
    }
    if name.len() > MAX_NAME_LEN {
        return bad(format!("{} characters, at most {MAX_NAME_LEN}", name.len()));
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.')))
    {
        return bad(format!(
            "character {c:?} is not allowed (use A-Z a-z 0-9 _ - .)"
        ));
    }
    if name.starts_with('.') || name.starts_with('-') {
        return bad("must not start with '.' or '-'".into());
    }
    Ok(())
}

/// The iceoryx2 service names of one plant, all under `neuropilot/<name>/`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// The plant's name.
    pub plant: String,
    /// Publish-subscribe of [`PlantState`]: `neuropilot/<name>/state`.
    pub state: String,
    /// Publish-subscribe of [`ControlMsg`]: `neuropilot/<name>/control`.
    pub control: String,
    /// Event service waking the plant: `neuropilot/<name>/to_plant`.
    pub to_plant: String,
    /// Event service waking the controller side: `neuropilot/<name>/from_plant`.
    pub from_plant: String,
    /// Raw ping payloads (bench): `neuropilot/<name>/ping`.
    pub ping: String,
    /// Raw pong payloads (bench): `neuropilot/<name>/pong`.
    pub pong: String,
    /// The iceoryx2 node name of the plant process: `neuropilot-plant/<name>`.
    pub plant_node: String,
}

impl ServiceNames {
    /// The names for plant `name` (validated).
    pub fn new(name: &str) -> Result<Self, ShmError> {
        validate_name(name)?;
        Ok(Self::derive(name))
    }

    /// The names with `{name}` where the plant's name goes (for other languages' adapters).
    pub fn template() -> Self {
        Self::derive("{name}")
    }

    fn derive(name: &str) -> Self {
        let s = |suffix: &str| format!("neuropilot/{name}/{suffix}");
        ServiceNames {
            plant: name.to_string(),
            state: s("state"),
            control: s("control"),
            to_plant: s("to_plant"),
            from_plant: s("from_plant"),
            ping: s("ping"),
            pong: s("pong"),
            plant_node: format!("neuropilot-plant/{name}"),
        }
    }
}

/// Settings of every publish-subscribe service (both sides open with these, so they match).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct PubSubSettings {
    /// A full subscriber buffer drops the oldest sample rather than blocking the publisher.
    pub enable_safe_overflow: bool,
    /// Samples a subscriber buffers.
    pub subscriber_max_buffer_size: usize,
    /// Samples a late subscriber receives on connecting.
    pub history_size: usize,
    /// Publishers at most.
    pub max_publishers: usize,
    /// Subscribers at most.
    pub max_subscribers: usize,
    /// Nodes at most.
    pub max_nodes: usize,
}

/// The publish-subscribe settings in use.
pub const PUBSUB: PubSubSettings = PubSubSettings {
    enable_safe_overflow: true,
    subscriber_max_buffer_size: 4,
    history_size: 0,
    max_publishers: 4,
    max_subscribers: 8,
    max_nodes: 16,
};

/// The settings of the control service: [`PUBSUB`] with one publisher at most, so that a plant
/// gets at most one commanding controller, enforced by iceoryx2 itself when the second
/// publisher is made (no check-then-create race).
pub const CONTROL_PUBSUB: PubSubSettings = PubSubSettings {
    max_publishers: 1,
    ..PUBSUB
};

/// Settings of every event service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct EventSettings {
    /// Notifiers at most.
    pub max_notifiers: usize,
    /// Listeners at most.
    pub max_listeners: usize,
    /// Nodes at most.
    pub max_nodes: usize,
    /// Largest event id.
    pub event_id_max_value: usize,
}

/// The event settings in use.
pub const EVENT: EventSettings = EventSettings {
    max_notifiers: 8,
    max_listeners: 8,
    max_nodes: 16,
    event_id_max_value: 8,
};

/// One field of a payload: where it lies and what it holds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct FieldLayout {
    /// The field's name.
    pub name: &'static str,
    /// Byte offset in the payload.
    pub offset: usize,
    /// Bytes it takes.
    pub size: usize,
    /// Element type (`u32`, `u64`, `f64`).
    #[serde(rename = "type")]
    pub ty: &'static str,
    /// Elements (1 for a scalar).
    pub count: usize,
}

/// A payload's layout and its iceoryx2 type name.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct PayloadLayout {
    /// The type name both sides register (`#[type_name]`).
    pub type_name: &'static str,
    /// `size_of`.
    pub size: usize,
    /// `align_of`.
    pub align: usize,
    /// The fields in order.
    pub fields: Vec<FieldLayout>,
}

/// Everything another language's adapter must agree on, generated from the definitions here
/// (what `neuropilot export wire` prints).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WireLayout {
    /// `PlantState` and `ControlMsg`.
    pub payloads: std::collections::BTreeMap<&'static str, PayloadLayout>,
    /// Service and node names, `{name}` standing for the plant's name.
    pub services: ServiceNamesJson,
    /// Publish-subscribe settings.
    pub pubsub: PubSubSettings,
    /// The control service's publish-subscribe settings.
    pub control_pubsub: PubSubSettings,
    /// Event settings.
    pub event: EventSettings,
    /// Event ids, per event service.
    pub events: serde_json::Value,
    /// [`status`] bits.
    pub status: serde_json::Value,
    /// [`flags`] bits.
    pub flags: serde_json::Value,
    /// Size limits: `max_dim`, `max_controls`, `max_name_len`.
    pub limits: serde_json::Value,
    /// The name rule.
    pub name_rule: &'static str,
    /// A plant process's defaults: `heartbeat_ms`, `controller_timeout_ms`.
    pub plant_defaults: serde_json::Value,
    /// Where iceoryx2's files and segments go ([`iox_config`]): `dir_env`, `dir_default` and
    /// `prefix`, `{uid}` standing for the effective user id.
    pub iceoryx2: serde_json::Value,
}

/// [`ServiceNames`] as JSON.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ServiceNamesJson {
    /// `neuropilot/{name}/state`.
    pub state: String,
    /// `neuropilot/{name}/control`.
    pub control: String,
    /// `neuropilot/{name}/to_plant`.
    pub to_plant: String,
    /// `neuropilot/{name}/from_plant`.
    pub from_plant: String,
    /// `neuropilot/{name}/ping`.
    pub ping: String,
    /// `neuropilot/{name}/pong`.
    pub pong: String,
    /// `neuropilot-plant/{name}`.
    pub plant_node: String,
}

macro_rules! field {
    ($t:ty, $f:ident, $ty:literal, $count:expr) => {{
        let v: $t = <$t>::ZERO;
        FieldLayout {
            name: stringify!($f),
            offset: std::mem::offset_of!($t, $f),
            size: std::mem::size_of_val(&v.$f),
            ty: $ty,
            count: $count,
        }
    }};
}

/// The wire layout of this build.
pub fn layout() -> WireLayout {
    let mut payloads = std::collections::BTreeMap::new();
    payloads.insert(
        "PlantState",
        PayloadLayout {
            // SAFETY: reading the name has no precondition; the layout promise it stands for
            // is what this export lets another language's definition be checked against
            type_name: unsafe { <PlantState as ZeroCopySend>::type_name() },
            size: std::mem::size_of::<PlantState>(),
            align: std::mem::align_of::<PlantState>(),
            fields: vec![
                field!(PlantState, seq, "u64", 1),
                field!(PlantState, timestamp_ns, "u64", 1),
                field!(PlantState, time, "f64", 1),
                field!(PlantState, round_trip_ns, "u64", 1),
                field!(PlantState, pid, "u32", 1),
                field!(PlantState, dim, "u32", 1),
                field!(PlantState, controls, "u32", 1),
                field!(PlantState, status, "u32", 1),
                field!(PlantState, state, "f64", MAX_DIM),
            ],
        },
    );
    payloads.insert(
        "ControlMsg",
        PayloadLayout {
            // SAFETY: reading the name has no precondition; the layout promise it stands for
            // is what this export lets another language's definition be checked against
            type_name: unsafe { <ControlMsg as ZeroCopySend>::type_name() },
            size: std::mem::size_of::<ControlMsg>(),
            align: std::mem::align_of::<ControlMsg>(),
            fields: vec![
                field!(ControlMsg, seq, "u64", 1),
                field!(ControlMsg, timestamp_ns, "u64", 1),
                field!(ControlMsg, tick_ns, "u64", 1),
                field!(ControlMsg, dim, "u32", 1),
                field!(ControlMsg, flags, "u32", 1),
                field!(ControlMsg, control, "f64", MAX_CONTROLS),
            ],
        },
    );
    let t = ServiceNames::template();
    WireLayout {
        payloads,
        services: ServiceNamesJson {
            state: t.state,
            control: t.control,
            to_plant: t.to_plant,
            from_plant: t.from_plant,
            ping: t.ping,
            pong: t.pong,
            plant_node: t.plant_node,
        },
        pubsub: PUBSUB,
        control_pubsub: CONTROL_PUBSUB,
        event: EVENT,
        events: serde_json::json!({
            "to_plant": {"control": EVENT_CONTROL, "ping": EVENT_PING},
            "from_plant": {"state": EVENT_STATE, "pong": EVENT_PONG},
        }),
        status: serde_json::json!({
            "heartbeat": status::HEARTBEAT,
            "holding": status::HOLDING,
            "stopping": status::STOPPING,
        }),
        flags: serde_json::json!({"reached": flags::REACHED, "reset": flags::RESET}),
        limits: serde_json::json!({
            "max_dim": MAX_DIM,
            "max_controls": MAX_CONTROLS,
            "max_name_len": MAX_NAME_LEN,
        }),
        name_rule: "1 to max_name_len characters of A-Z a-z 0-9 _ - ., not starting with . or -",
        plant_defaults: serde_json::json!({
            "heartbeat_ms": DEFAULT_HEARTBEAT.as_millis() as u64,
            "controller_timeout_ms": DEFAULT_CONTROLLER_TIMEOUT.as_millis() as u64,
        }),
        iceoryx2: serde_json::json!({
            "dir_env": SHM_DIR_ENV,
            "dir_default": "/tmp/neuropilot-{uid}",
            "dir_mode": 0o700,
            "prefix": "iox2_np{uid}_",
        }),
    }
}

/// The iceoryx2 service flavour used throughout (inter-process, ports not `Send`).
pub type Ipc = ipc::Service;

pub(crate) fn ipc_err(what: impl Into<String>, e: impl std::fmt::Debug) -> ShmError {
    ShmError::Ipc {
        what: what.into(),
        detail: format!("{e:?}"),
    }
}

/// The environment variable that names the directory of iceoryx2's files, for the server,
/// `neuropilot plant` and the Python `ShmPlant` alike (see [`shm_dir`]).
pub const SHM_DIR_ENV: &str = "NEUROPILOT_SHM_DIR";

/// The directory of iceoryx2's files (nodes, services): `$NEUROPILOT_SHM_DIR`, else
/// `/tmp/neuropilot-<uid>`, private to the user (mode 0700), so no other user can plant a
/// service or a node where this one looks.
pub fn shm_dir() -> std::path::PathBuf {
    match std::env::var_os(SHM_DIR_ENV) {
        Some(d) if !d.is_empty() => std::path::PathBuf::from(d),
        // SAFETY: geteuid has no preconditions and cannot fail
        _ => std::path::PathBuf::from(format!("/tmp/neuropilot-{}", unsafe { libc::geteuid() })),
    }
}

/// The prefix of this user's shared-memory segments (`/dev/shm/iox2_np<uid>_…`): two users'
/// plants of one name never meet.
pub fn shm_prefix() -> String {
    // SAFETY: as above
    format!("iox2_np{}_", unsafe { libc::geteuid() })
}

/// The iceoryx2 configuration of every node here: its files in [`shm_dir`] (made private when
/// absent, tightened to 0700 when this user owns it, refused when another user does) and its
/// segments under [`shm_prefix`]. Made once per process.
pub fn iox_config() -> Result<&'static Config, ShmError> {
    static CONFIG: std::sync::OnceLock<Result<Config, String>> = std::sync::OnceLock::new();
    CONFIG
        .get_or_init(|| {
            use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
            let dir = shm_dir();
            let show = dir.display().to_string();
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o700)
                .create(&dir)
                .map_err(|e| format!("{show}: {e}"))?;
            let meta = std::fs::metadata(&dir).map_err(|e| format!("{show}: {e}"))?;
            // SAFETY: as above
            let me = unsafe { libc::geteuid() };
            if !meta.is_dir() || meta.uid() != me {
                return Err(format!(
                    "{show} is not a directory of this user (uid {me}); set {SHM_DIR_ENV} to one"
                ));
            }
            if meta.mode() & 0o077 != 0 {
                std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700))
                    .map_err(|e| format!("{show}: making it private: {e}"))?;
            }
            let mut root = show.clone();
            if !root.ends_with('/') {
                root.push('/');
            }
            let mut config = Config::global_config().clone();
            config
                .global
                .set_root_path(&Path::new(root.as_bytes()).map_err(|e| format!("{show}: {e:?}"))?);
            config.global.prefix = FileName::new(shm_prefix().as_bytes())
                .map_err(|e| format!("segment prefix: {e:?}"))?;
            Ok(config)
        })
        .as_ref()
        .map_err(|why| ShmError::Invalid {
            what: "shared-memory directory".into(),
            reason: why.clone(),
        })
}

/// An iceoryx2 node. `handle_signals = false` leaves SIGINT/SIGTERM to the host process (the
/// server); the plant process lets iceoryx2 catch them and exits cleanly.
pub fn create_node(name: &str, handle_signals: bool) -> Result<Node<Ipc>, ShmError> {
    static QUIET: std::sync::Once = std::sync::Once::new();
    // iceoryx2 warns on every start that it runs without a config file; keep its log to errors
    // unless the user asks for more with IOX2_LOG_LEVEL
    QUIET.call_once(|| iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error));
    let node_name = NodeName::new(name).map_err(|e| ipc_err(format!("node name {name:?}"), e))?;
    NodeBuilder::new()
        .config(iox_config()?)
        .name(&node_name)
        .signal_handling_mode(if handle_signals {
            SignalHandlingMode::HandleTerminationRequests
        } else {
            SignalHandlingMode::Disabled
        })
        .create::<Ipc>()
        .map_err(|e| ipc_err("creating an iceoryx2 node", e))
}

fn service_name(name: &str) -> Result<ServiceName, ShmError> {
    ServiceName::new(name).map_err(|e| ipc_err(format!("service name {name:?}"), e))
}

/// Retries `open_or_create` a few times: two processes creating the same service at the same
/// moment makes one of them fail transiently.
fn retry<T, E: std::fmt::Debug>(
    what: &str,
    mut f: impl FnMut() -> Result<T, E>,
) -> Result<T, ShmError> {
    let mut last = None;
    for _ in 0..100 {
        match f() {
            Ok(v) => return Ok(v),
            Err(e) => last = Some(e),
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Err(ipc_err(what, last))
}

/// A publish-subscribe service of `T` with the settings both sides use ([`CONTROL_PUBSUB`] for
/// `ControlMsg`, the control service; [`PUBSUB`] for the others).
pub fn pubsub<T: ZeroCopySend + std::fmt::Debug + 'static>(
    node: &Node<Ipc>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>, ShmError> {
    let sn = service_name(name)?;
    let settings = if std::any::TypeId::of::<T>() == std::any::TypeId::of::<ControlMsg>() {
        CONTROL_PUBSUB
    } else {
        PUBSUB
    };
    retry(&format!("opening service {name}"), || {
        node.service_builder(&sn)
            .publish_subscribe::<T>()
            .enable_safe_overflow(settings.enable_safe_overflow)
            .subscriber_max_buffer_size(settings.subscriber_max_buffer_size)
            .history_size(settings.history_size)
            .max_publishers(settings.max_publishers)
            .max_subscribers(settings.max_subscribers)
            .max_nodes(settings.max_nodes)
            .open_or_create()
    })
}

/// The control publisher of plant `plant` on service `name`: [`ShmError::PlantBusy`] when
/// another controller holds it (the service takes one publisher; iceoryx2 refuses a second).
pub fn control_publisher(
    node: &Node<Ipc>,
    name: &str,
    plant: &str,
) -> Result<Publisher<Ipc, ControlMsg, ()>, ShmError> {
    pubsub::<ControlMsg>(node, name)?
        .publisher_builder()
        .create()
        .map_err(|e| match e {
            iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
                ShmError::PlantBusy {
                    name: plant.to_string(),
                }
            }
            e => ipc_err(format!("publisher on {name}"), e),
        })
}

/// An event service with the settings both sides use.
pub fn event(
    node: &Node<Ipc>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, ShmError> {
    let sn = service_name(name)?;
    retry(&format!("opening service {name}"), || {
        node.service_builder(&sn)
            .event()
            .max_notifiers(EVENT.max_notifiers)
            .max_listeners(EVENT.max_listeners)
            .max_nodes(EVENT.max_nodes)
            .event_id_max_value(EVENT.event_id_max_value)
            .open_or_create()
    })
}

/// A publisher on `name`.
pub fn publisher<T: ZeroCopySend + std::fmt::Debug + 'static>(
    node: &Node<Ipc>,
    name: &str,
) -> Result<Publisher<Ipc, T, ()>, ShmError> {
    pubsub::<T>(node, name)?
        .publisher_builder()
        .create()
        .map_err(|e| ipc_err(format!("publisher on {name}"), e))
}

/// A subscriber on `name`.
pub fn subscriber<T: ZeroCopySend + std::fmt::Debug + 'static>(
    node: &Node<Ipc>,
    name: &str,
) -> Result<Subscriber<Ipc, T, ()>, ShmError> {
    pubsub::<T>(node, name)?
        .subscriber_builder()
        .create()
        .map_err(|e| ipc_err(format!("subscriber on {name}"), e))
}

/// A notifier on event service `name`.
pub fn notifier(node: &Node<Ipc>, name: &str) -> Result<Notifier<Ipc>, ShmError> {
    event(node, name)?
        .notifier_builder()
        .create()
        .map_err(|e| ipc_err(format!("notifier on {name}"), e))
}

/// A listener on event service `name`.
pub fn listener(node: &Node<Ipc>, name: &str) -> Result<Listener<Ipc>, ShmError> {
    event(node, name)?
        .listener_builder()
        .create()
        .map_err(|e| ipc_err(format!("listener on {name}"), e))
}

/// Publishes `value` by copy (the payloads are ~100 bytes: a copy is cheaper than the loan API's
/// bookkeeping would save) and wakes the other side with event `id`.
pub fn send<T: ZeroCopySend + std::fmt::Debug + Copy + 'static>(
    publisher: &Publisher<Ipc, T, ()>,
    notifier: &Notifier<Ipc>,
    id: usize,
    value: T,
) -> Result<(), ShmError> {
    publisher
        .send_copy(value)
        .map_err(|e| ipc_err("publishing", e))?;
    notifier
        .notify_with_custom_event_id(EventId::new(id))
        .map_err(|e| ipc_err("notifying", e))?;
    Ok(())
}

/// Where a plant's node stands, by the process id it publishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeLiveness {
    /// A live iceoryx2 node of that process exists.
    Alive,
    /// Its node is dead (the process died without cleaning up).
    Dead,
    /// No node of that process is registered any more (it exited or was cleaned up).
    Gone,
}

/// Looks up the node called `node_name` of process `pid` (iceoryx2's dead-node detection); with
/// `remove_stale`, a dead one has its stale resources removed on the way.
pub fn node_liveness(
    node_name: &str,
    pid: u32,
    remove_stale: bool,
) -> Result<NodeLiveness, ShmError> {
    let mut found = NodeLiveness::Gone;
    Node::<Ipc>::list(iox_config()?, |state| {
        match state {
            NodeState::Alive(view) => {
                if let Some(d) = view.details() {
                    if d.name().as_str() == node_name && d.process_id().value() as u32 == pid {
                        found = NodeLiveness::Alive;
                        return CallbackProgression::Stop;
                    }
                }
            }
            NodeState::Dead(view) => {
                let ours = view.details().as_ref().is_some_and(|d| {
                    d.name().as_str() == node_name && d.process_id().value() as u32 == pid
                });
                if ours {
                    found = NodeLiveness::Dead;
                    if remove_stale {
                        let _ = view.try_remove_stale_resources();
                    }
                    return CallbackProgression::Stop;
                }
            }
            _ => {}
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ipc_err("listing iceoryx2 nodes", e))?;
    Ok(found)
}

/// Process ids of live nodes called `node_name`.
pub fn live_nodes_named(node_name: &str) -> Result<Vec<u32>, ShmError> {
    let mut pids = vec![];
    Node::<Ipc>::list(iox_config()?, |state| {
        if let NodeState::Alive(view) = state {
            if let Some(d) = view.details() {
                if d.name().as_str() == node_name {
                    pids.push(d.process_id().value() as u32);
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ipc_err("listing iceoryx2 nodes", e))?;
    Ok(pids)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_validated_and_derived() {
        let n = ServiceNames::new("arm-1.sim_2").unwrap();
        assert_eq!(n.state, "neuropilot/arm-1.sim_2/state");
        assert_eq!(n.control, "neuropilot/arm-1.sim_2/control");
        for bad in ["", "a/b", "a b", ".hidden", "-x", "ü", &"x".repeat(65)] {
            assert!(
                matches!(ServiceNames::new(bad), Err(ShmError::InvalidName { .. })),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn the_exported_layout_covers_every_byte_of_each_payload() {
        let l = layout();
        for (name, p) in &l.payloads {
            // fields in order, without gaps or overlap, up to the payload's size
            let mut at = 0;
            for f in &p.fields {
                assert_eq!(f.offset, at, "{name}.{}", f.name);
                assert_eq!(
                    f.size,
                    8 * f.count.max(1) / if f.ty == "u32" { 2 } else { 1 }
                );
                at += f.size;
            }
            assert_eq!(at, p.size, "{name}");
        }
        assert_eq!(
            l.payloads["PlantState"].type_name,
            "neuropilot.shm.PlantState.v1"
        );
        assert_eq!(
            l.payloads["ControlMsg"].type_name,
            "neuropilot.shm.ControlMsg.v1"
        );
        assert_eq!(l.services.state, "neuropilot/{name}/state");
        let named = ServiceNames::new("p1").unwrap();
        assert_eq!(l.services.to_plant.replace("{name}", "p1"), named.to_plant);
        assert_eq!(
            l.services.plant_node.replace("{name}", "p1"),
            named.plant_node
        );
    }

    #[test]
    fn payloads_have_fixed_sizes_and_checked_controls() {
        assert_eq!(std::mem::size_of::<PlantState>(), 112);
        assert_eq!(std::mem::size_of::<ControlMsg>(), 160);
        assert!(ControlMsg::new(0, &[0.0; 17], 0, 0).is_err());
        assert!(ControlMsg::new(0, &[f64::NAN], 0, 0).is_err());
        let c = ControlMsg::new(3, &[1.0, 2.0], flags::REACHED, 5).unwrap();
        assert_eq!(c.control(), &[1.0, 2.0]);
        assert!(monotonic_ns() > 0);
    }
}
