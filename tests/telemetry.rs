//! Telemetry: the trace file has every layer of every tick, `/metrics` is Prometheus
//! text whose per-layer histograms count the ticks, and the dashboard renders in headless
//! Chromium (skipped with a message when `/usr/bin/chromium` is absent).
//!
//! The `tracing` subscriber and the `metrics` recorder are process-wide, so the tests share one
//! subscriber (with the trace-file layer) and run one at a time.

use neuropilot::grpc::proto;
use neuropilot::grpc::proto::controller_client::ControllerClient;
use neuropilot::grpc::RunningServer;
use neuropilot::service::{NoWeights, ServiceConfig};
use neuropilot::telemetry::{self, TelemetryConfig, TelemetryGuard};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());
static TELEMETRY: OnceLock<Mutex<TelemetryGuard>> = OnceLock::new();

fn tmp(name: &str) -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR")).join(name)
}

/// The process's subscriber: logs at `warn` unless RUST_LOG says otherwise, and the trace file.
fn telemetry() -> &'static Mutex<TelemetryGuard> {
    TELEMETRY.get_or_init(|| {
        if std::env::var_os("RUST_LOG").is_none() {
            std::env::set_var("RUST_LOG", "warn");
        }
        let cfg = TelemetryConfig {
            trace_file: Some(tmp("telemetry-initial-trace.json")),
            ..TelemetryConfig::default()
        };
        Mutex::new(telemetry::init(&cfg).expect("telemetry starts"))
    })
}

/// Creates a session and runs `ticks` closed-loop ticks on one StreamControl stream; returns
/// the session id. The state follows the planned velocity with Euler steps (any states do).
async fn run_ticks(url: String, ticks: u64) -> String {
    use neuropilot::client::{rotation_plant, session, world, Client};
    let mut client = Client::connect(&url).await.expect("connects");
    let info = client
        .create_session(session(
            world(&[0.0, 0.0], &[1.0, 1.0], &[16, 16], vec![]),
            rotation_plant(std::f64::consts::FRAC_PI_2),
        ))
        .await
        .expect("session");
    let mut stream = client.open_stream(&info.session_id).await.expect("stream");
    let mut q = vec![0.9, 0.9];
    for seq in 0..ticks {
        let r = stream
            .tick(&q, (seq == 0).then_some(&[0.1, 0.1][..]), None)
            .await
            .expect("reply");
        assert_eq!(r.seq, seq);
        if !r.reached {
            let v = &r.planned_velocity;
            q = vec![q[0] + 0.01 * v[0], q[1] + 0.01 * v[1]];
        }
    }
    drop(stream);
    client.close(&info.session_id).await.expect("closed");
    info.session_id
}

/// A span argument as written by tracing-chrome (values are recorded with `Debug`).
fn arg(e: &Value, key: &str) -> Option<String> {
    match &e["args"][key] {
        Value::String(s) => Some(s.trim_matches('"').to_string()),
        Value::Null => None,
        v => Some(v.to_string()),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trace_file_has_every_layer_of_every_tick() {
    let _serial = SERIAL.lock().await;
    let path = tmp("telemetry-trace.json");
    telemetry()
        .lock()
        .unwrap()
        .chrome()
        .expect("trace file on")
        .restart(&path)
        .unwrap();
    let server = RunningServer::start(
        "127.0.0.1:0".parse().unwrap(),
        ServiceConfig::default(),
        Arc::new(NoWeights),
    )
    .await
    .unwrap();
    const TICKS: u64 = 40;
    let id = run_ticks(server.url(), TICKS).await;
    server.shutdown().await.unwrap();
    // finish this file (the writer thread closes the JSON array) and continue elsewhere
    telemetry()
        .lock()
        .unwrap()
        .chrome()
        .unwrap()
        .restart(&tmp("telemetry-after.json"))
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let events: Vec<Value> = loop {
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        if let Ok(v) = serde_json::from_str::<Vec<Value>>(&text) {
            break v;
        }
        assert!(
            Instant::now() < deadline,
            "the trace never became valid JSON"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let ours: Vec<&Value> = events
        .iter()
        .filter(|e| arg(e, "session").as_deref() == Some(id.as_str()))
        .collect();
    // the session's root span: its async id is the track of everything below it
    let root = ours
        .iter()
        .find(|e| e["ph"] == "b" && e["name"] == "session")
        .expect("a session span");
    let track = root["id"].clone();
    let all: BTreeSet<u64> = (0..TICKS).collect();
    for name in ["grpc", "discretizing", "interneuron", "control"] {
        for ph in ["b", "e"] {
            let seqs: BTreeSet<u64> = ours
                .iter()
                .filter(|e| e["ph"] == ph && e["name"] == name)
                .map(|e| {
                    assert_eq!(e["id"], track, "{name} is on the session's track");
                    arg(e, "seq")
                        .expect("seq")
                        .parse()
                        .expect("seq is a number")
                })
                .collect();
            assert_eq!(seqs, all, "{name} ({ph}) spans of every tick");
        }
    }
    // structured fields of the discretizing layer
    let d = ours
        .iter()
        .find(|e| e["ph"] == "e" && e["name"] == "discretizing")
        .unwrap();
    for key in ["solver", "iterations", "residual", "blob"] {
        assert!(arg(d, key).is_some(), "discretizing has {key}: {d}");
    }
    assert!(arg(d, "blob").unwrap().parse::<usize>().unwrap() > 0);
}

async fn http_get(addr: std::net::SocketAddr, path: &str) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(addr)
        .await
        .expect("connects");
    let req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).await.unwrap();
    let text = String::from_utf8(buf).expect("utf-8");
    let (head, body) = text.split_once("\r\n\r\n").expect("a response");
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    (status, body.to_string())
}

/// Parses Prometheus text exposition strictly enough to reject anything malformed; returns
/// `series → value` (series = `name{labels}` as written).
fn parse_prometheus(text: &str) -> BTreeMap<String, f64> {
    let mut out = BTreeMap::new();
    let name_ok = |n: &str| {
        !n.is_empty()
            && n.chars().enumerate().all(|(i, c)| {
                c.is_ascii_alphabetic() || c == '_' || c == ':' || (i > 0 && c.is_ascii_digit())
            })
    };
    for line in text.lines() {
        if line.trim().is_empty() {
            continue;
        }
        if let Some(rest) = line.strip_prefix('#') {
            let mut w = rest.split_whitespace();
            match w.next() {
                Some("TYPE") => {
                    assert!(name_ok(w.next().unwrap()), "{line}");
                    let t = w.next().unwrap();
                    assert!(
                        ["counter", "gauge", "histogram", "summary", "untyped"].contains(&t),
                        "{line}"
                    );
                }
                Some("HELP") => assert!(name_ok(w.next().unwrap()), "{line}"),
                _ => {}
            }
            continue;
        }
        let (series, value) = line.rsplit_once(' ').expect("series value");
        let name = series.split('{').next().unwrap();
        assert!(name_ok(name), "bad metric name in {line:?}");
        if let Some(labels) = series.strip_prefix(name) {
            if !labels.is_empty() {
                assert!(labels.starts_with('{') && labels.ends_with('}'), "{line}");
                for pair in labels[1..labels.len() - 1].split(',') {
                    let (k, v) = pair.split_once('=').expect("label=value");
                    assert!(name_ok(k), "{line}");
                    assert!(v.starts_with('"') && v.ends_with('"'), "{line}");
                }
            }
        }
        let v: f64 = match value {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            "NaN" => f64::NAN,
            v => v
                .parse()
                .unwrap_or_else(|_| panic!("bad value in {line:?}")),
        };
        out.insert(series.to_string(), v);
    }
    out
}

fn get(m: &BTreeMap<String, f64>, series: &str) -> f64 {
    m.get(series).copied().unwrap_or(0.0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_are_prometheus_text_and_count_the_ticks() {
    let _serial = SERIAL.lock().await;
    let _ = telemetry();
    let config = ServiceConfig {
        telemetry: TelemetryConfig {
            metrics: Some("127.0.0.1:0".parse().unwrap()),
            ..TelemetryConfig::default()
        },
        ..ServiceConfig::default()
    };
    let server = RunningServer::start("127.0.0.1:0".parse().unwrap(), config, Arc::new(NoWeights))
        .await
        .unwrap();
    let maddr = server.metrics_addr.expect("metrics bound");
    let (status, before) = http_get(maddr, "/metrics").await;
    assert_eq!(status, 200);
    let before = parse_prometheus(&before);
    const TICKS: u64 = 25;
    run_ticks(server.url(), TICKS).await;
    // one NOT_FOUND
    let mut client = ControllerClient::connect(server.url()).await.unwrap();
    let e = client
        .get_session(proto::SessionRef {
            session_id: "nope".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    let (status, text) = http_get(maddr, "/metrics").await;
    assert_eq!(status, 200);
    let after = parse_prometheus(&text);
    for layer in ["discretizing", "interneuron", "control"] {
        let count = format!("neuropilot_layer_seconds_count{{layer=\"{layer}\"}}");
        let inf = format!("neuropilot_layer_seconds_bucket{{layer=\"{layer}\",le=\"+Inf\"}}");
        assert_eq!(
            get(&after, &count) - get(&before, &count),
            TICKS as f64,
            "{layer} histogram counts the ticks:\n{text}"
        );
        assert_eq!(
            get(&after, &inf),
            get(&after, &count),
            "{layer}: +Inf bucket = count"
        );
        assert!(
            get(
                &after,
                &format!("neuropilot_layer_seconds_sum{{layer=\"{layer}\"}}")
            ) > 0.0
        );
    }
    assert_eq!(
        get(&after, "neuropilot_ticks_total") - get(&before, "neuropilot_ticks_total"),
        TICKS as f64
    );
    assert_eq!(
        get(&after, "neuropilot_tick_seconds_count")
            - get(&before, "neuropilot_tick_seconds_count"),
        TICKS as f64
    );
    let nf = "neuropilot_errors_total{code=\"NOT_FOUND\"}";
    assert_eq!(get(&after, nf) - get(&before, nf), 1.0, "{text}");
    assert!(
        text.contains("neuropilot_solver_iterations_bucket{solver="),
        "{text}"
    );
    assert_eq!(
        get(&after, "neuropilot_active_sessions"),
        0.0,
        "the session was closed"
    );
    server.shutdown().await.unwrap();
}

async fn run(chrome: &Path, common: &[&str], extra: String, url: &str) -> std::process::Output {
    let mut cmd = std::process::Command::new(chrome);
    cmd.args(common).arg(extra).arg(url);
    tokio::task::spawn_blocking(move || cmd.output().expect("chromium runs"))
        .await
        .unwrap()
}

fn chromium() -> Option<PathBuf> {
    ["/usr/bin/chromium", "/usr/bin/chromium-browser"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_renders_in_headless_chromium() {
    let _serial = SERIAL.lock().await;
    let _ = telemetry();
    let demo = neuropilot::apps::watch::start(neuropilot::apps::watch::DemoConfig {
        telemetry: TelemetryConfig {
            dashboard: Some("127.0.0.1:0".parse().unwrap()),
            ..TelemetryConfig::default()
        },
        cells: 24,
        pace: Duration::from_millis(2),
        ..Default::default()
    })
    .await
    .expect("demo starts");
    let addr = demo.server.dashboard_addr.expect("dashboard bound");
    // the page is self-contained: nothing fetched from elsewhere
    let (status, page) = http_get(addr, "/").await;
    assert_eq!(status, 200);
    assert!(page.contains("<canvas id=\"field\""));
    for external in ["http://", "https://", "//cdn", "src=\"http"] {
        assert!(!page.contains(external), "the page references {external}");
    }
    // the demo ticks; the field endpoint answers once the session has a state
    let deadline = Instant::now() + Duration::from_secs(30);
    let field: Value = loop {
        let (status, body) = http_get(addr, "/api/field").await;
        if status == 200 {
            break serde_json::from_str(&body).unwrap();
        }
        assert!(Instant::now() < deadline, "no field: {status} {body}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(field["cells"], serde_json::json!([24, 24]));
    assert!(
        field["active"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a == false),
        "obstacles"
    );
    assert!(!field["path"].as_array().unwrap().is_empty());

    let Some(chrome) = chromium() else {
        eprintln!(
            "SKIPPED the headless-Chromium part: /usr/bin/chromium not found \
             (install it with .ci/install-chromium.sh); the page and its endpoints were checked"
        );
        demo.stop().await.unwrap();
        return;
    };
    let url = format!("http://{addr}/");
    let shot = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png");
    let _ = std::fs::remove_file(&shot);
    let common = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        "--window-size=1100,1000",
        "--run-all-compositor-stages-before-draw",
        "--timeout=10000",
    ];
    let dom = run(&chrome, &common, "--dump-dom".into(), &url).await;
    let dom = String::from_utf8_lossy(&dom.stdout).to_string();
    let shot_out = run(
        &chrome,
        &common,
        format!("--screenshot={}", shot.display()),
        &url,
    )
    .await;
    demo.stop().await.unwrap();
    let cell = |id: &str| -> String {
        let key = format!("id=\"{id}\">");
        let at = dom
            .find(&key)
            .unwrap_or_else(|| panic!("{id} in the DOM:\n{dom}"))
            + key.len();
        dom[at..].split('<').next().unwrap().to_string()
    };
    for layer in ["discretizing", "interneuron", "control"] {
        let v = cell(&format!("lat-{layer}"));
        assert!(v.parse::<f64>().is_ok(), "{layer} timing shown: {v:?}");
    }
    let points: usize = cell("path-points").parse().expect("path points");
    assert!(points > 0, "the path is drawn");
    assert!(
        shot.exists() && std::fs::metadata(&shot).unwrap().len() > 10_000,
        "screenshot saved: {}",
        String::from_utf8_lossy(&shot_out.stderr)
    );
    eprintln!("dashboard screenshot: {}", shot.display());
}
