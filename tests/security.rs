//! A trusted transport: TLS (and mutual TLS) with the test certificates of `tests/data/tls`, the
//! bearer token on every RPC but health, the dashboard honouring the token, reflection in both
//! versions.

mod common;

use neuropilot::client::{rotation_plant, session, world, Client, ClientError, ClientOptions};
use neuropilot::grpc::RunningServer;
use neuropilot::service::config::Security;
use neuropilot::service::{NoWeights, ServiceConfig};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::AsyncReadExt;
use tokio::net::TcpStream;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
use tonic::Code;

fn tls_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/tls")
}

/// TLS with the test certificates, no token, every other setting default.
fn tls_security() -> Security {
    Security {
        tls_cert: Some(tls_dir().join("server.pem")),
        tls_key: Some(tls_dir().join("server.key")),
        ..Default::default()
    }
}

/// A bound on waits that must end (a hang guard, not a timing claim).
const ENDS: Duration = Duration::from_secs(30);

fn read(name: &str) -> Vec<u8> {
    std::fs::read(tls_dir().join(name)).unwrap()
}

fn token_file(token: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("np-token-{}-{}", std::process::id(), token.len()));
    std::fs::write(&p, format!("  {token}\n")).unwrap();
    p
}

async fn start(security: Security, dashboard: bool) -> RunningServer {
    let mut config = ServiceConfig {
        security,
        ..Default::default()
    };
    if dashboard {
        config.telemetry.dashboard = Some("127.0.0.1:0".parse().unwrap());
    }
    start_config(config).await
}

async fn start_config(config: ServiceConfig) -> RunningServer {
    RunningServer::start("127.0.0.1:0".parse().unwrap(), config, Arc::new(NoWeights))
        .await
        .expect("server starts")
}

fn request() -> neuropilot::grpc::proto::CreateSessionRequest {
    session(
        world(&[0.0, 0.0], &[1.0, 1.0], &[8, 8], vec![]),
        rotation_plant(1.0),
    )
}

fn code(r: Result<impl Sized, ClientError>) -> Code {
    match r {
        Ok(_) => Code::Ok,
        Err(ClientError::Status(s)) => s.code(),
        Err(e) => panic!("not a status: {e}"),
    }
}

fn url(server: &RunningServer) -> String {
    format!("https://localhost:{}", server.addr.port())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_tls_every_rpc_but_health_needs_the_token() {
    let sec = Security {
        auth_token_file: Some(token_file("s3cret-token")),
        ..tls_security()
    };
    let server = start(sec, false).await;
    let with = |token: Option<&str>| ClientOptions {
        token: token.map(str::to_string),
        root_cert: Some(read("ca.pem")),
        identity: None,
    };
    // the token in the file, trimmed: accepted
    let mut good = Client::connect_with(&url(&server), &with(Some("s3cret-token")))
        .await
        .unwrap();
    let info = good.create_session(request()).await.unwrap();
    // no token, a wrong one, another scheme: UNAUTHENTICATED, for every RPC
    for token in [None, Some("wrong"), Some("s3cret-token-and-more")] {
        let mut bad = Client::connect_with(&url(&server), &with(token))
            .await
            .unwrap();
        assert_eq!(
            code(bad.create_session(request()).await),
            Code::Unauthenticated
        );
        assert_eq!(
            code(bad.close(&info.session_id).await),
            Code::Unauthenticated
        );
        let list = bad
            .raw()
            .list_sessions(neuropilot::grpc::proto::ListSessionsRequest {})
            .await;
        assert_eq!(list.unwrap_err().code(), Code::Unauthenticated);
        let stream = bad
            .drive(
                &info.session_id,
                &[0.9, 0.9],
                &[0.1, 0.1],
                |q, _, _| q.to_vec(),
                0.01,
                3,
            )
            .await;
        assert_eq!(code(stream), Code::Unauthenticated);
    }
    // health needs no token
    let channel = Endpoint::from_shared(url(&server))
        .unwrap()
        .tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read("ca.pem"))))
        .unwrap()
        .connect()
        .await
        .unwrap();
    common::assert_serving(channel.clone(), "").await;
    // a plaintext client gets nowhere
    let plain = Client::connect(&format!("http://127.0.0.1:{}", server.addr.port())).await;
    if let Ok(mut p) = plain {
        assert_ne!(code(p.create_session(request()).await), Code::Ok);
    }
    assert_eq!(code(good.close(&info.session_id).await), Code::Ok);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_wants_a_client_certificate_signed_by_the_ca() {
    let sec = Security {
        tls_client_ca: Some(tls_dir().join("ca.pem")),
        ..tls_security()
    };
    let server = start(sec, false).await;
    let mut opts = ClientOptions {
        token: None,
        root_cert: Some(read("ca.pem")),
        identity: None,
    };
    // without a certificate the handshake (or the first call) fails
    match Client::connect_with(&url(&server), &opts).await {
        Err(_) => {}
        Ok(mut c) => assert!(c.create_session(request()).await.is_err()),
    }
    opts.identity = Some((read("client.pem"), read("client.key")));
    let mut c = Client::connect_with(&url(&server), &opts).await.unwrap();
    assert_eq!(code(c.create_session(request()).await), Code::Ok);
    server.shutdown().await.unwrap();
}

async fn http_get(addr: std::net::SocketAddr, path: &str, auth: Option<&str>) -> u16 {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let auth = auth.map_or(String::new(), |t| format!("Authorization: Bearer {t}\r\n"));
    let req = format!("GET {path} HTTP/1.1\r\nHost: x\r\n{auth}Connection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out.split_whitespace().nth(1).unwrap().parse().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_honours_the_token() {
    let sec = Security {
        auth_token_file: Some(token_file("dash")),
        ..Default::default()
    };
    let server = start(sec, true).await;
    let addr = server.dashboard_addr.unwrap();
    assert_eq!(http_get(addr, "/api/sessions", None).await, 401);
    assert_eq!(http_get(addr, "/api/sessions", Some("nope")).await, 401);
    assert_eq!(http_get(addr, "/api/sessions", Some("dash")).await, 200);
    assert_eq!(http_get(addr, "/?token=dash", None).await, 200);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_answers_in_v1_and_v1alpha() {
    use tokio_stream::StreamExt;
    let (server, _) = common::start_default().await;
    let channel = Endpoint::from_shared(server.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut alpha =
        tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient::new(
            channel,
        );
    let ask = tonic_reflection::pb::v1alpha::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest::ListServices(
                String::new(),
            ),
        ),
    };
    let mut replies = alpha
        .server_reflection_info(tokio_stream::iter(vec![ask]))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.next().await.unwrap().unwrap();
    let Some(
        tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse::ListServicesResponse(
            list,
        ),
    ) = reply.message_response
    else {
        panic!("not a service list: {reply:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"neuropilot.v1.Controller".to_string()),
        "{names:?}"
    );
    server.shutdown().await.unwrap();
}

/// Waits until the server closes `s`: a read gives end of file or an error (bytes it sends
/// first, such as a TLS alert, are passed over). Panics when that does not happen within
/// [`ENDS`].
async fn closed_by_server(s: &mut TcpStream, what: &str) {
    let mut buf = [0u8; 512];
    let closed = async {
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(_) => continue,
            }
        }
    };
    tokio::time::timeout(ENDS, closed)
        .await
        .unwrap_or_else(|_| panic!("{what}: the server kept the connection open"));
}

/// True while the server has neither sent anything on `s` nor closed it.
fn still_open(s: &TcpStream) -> bool {
    let mut buf = [0u8; 1];
    matches!(s.try_read(&mut buf), Err(e) if e.kind() == std::io::ErrorKind::WouldBlock)
}

/// A TLS channel to `server` trusting the test CA.
async fn tls_channel(server: &RunningServer) -> Result<tonic::transport::Channel, String> {
    Endpoint::from_shared(url(server))
        .unwrap()
        .tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read("ca.pem"))))
        .unwrap()
        .connect()
        .await
        .map_err(|e| format!("{e:?}"))
}

/// Health over a new TLS connection answers SERVING.
async fn health_over_new_connection(
    server: &RunningServer,
) -> Result<tonic::transport::Channel, String> {
    let channel = tls_channel(server).await?;
    let status = tonic_health::pb::health_client::HealthClient::new(channel.clone())
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .map_err(|e| format!("{e:?}"))?
        .into_inner()
        .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    Ok(channel)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_that_does_not_finish_its_handshake_is_closed() {
    // TLS: a client that connects and sends nothing; the same for a plaintext server, where the
    // handshake is the client's first bytes
    for tls in [true, false] {
        let mut security = if tls {
            tls_security()
        } else {
            Security::default()
        };
        security.handshake_timeout_ms = 200;
        let server = start(security, false).await;
        let mut silent = TcpStream::connect(server.addr).await.unwrap();
        closed_by_server(&mut silent, &format!("a silent client, tls {tls}")).await;
        // a client that does its handshake is served all the same
        let mut c = Client::connect_with(
            &format!("http://127.0.0.1:{}", server.addr.port()),
            &ClientOptions {
                root_cert: tls.then(|| read("ca.pem")),
                ..Default::default()
            },
        )
        .await
        .unwrap();
        let info = c.create_session(request()).await.unwrap();
        assert_eq!(code(c.close(&info.session_id).await), Code::Ok);
        server.shutdown().await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn at_the_connection_cap_handshakes_are_dropped_first() {
    let mut config = ServiceConfig {
        security: Security {
            // long: every close below is the cap's doing, not the timeout's
            handshake_timeout_ms: 600_000,
            ..tls_security()
        },
        ..Default::default()
    };
    config.limits.max_connections = 4;
    let server = start_config(config).await;
    // four connections that never start their handshake fill the cap
    let mut silent = vec![];
    for _ in 0..4 {
        silent.push(TcpStream::connect(server.addr).await.unwrap());
    }
    // a real client still gets health: the oldest silent connection made room for it
    let first = health_over_new_connection(&server)
        .await
        .expect("a client at the cap of silent connections");
    closed_by_server(&mut silent[0], "the oldest silent connection").await;
    for (i, s) in silent.iter().enumerate().skip(1) {
        assert!(still_open(s), "silent connection {i} was closed too");
    }
    // three more established connections take the whole cap: the silent ones all make room
    let mut clients = vec![first];
    for _ in 0..3 {
        clients.push(health_over_new_connection(&server).await.unwrap());
    }
    for (i, s) in silent.iter_mut().enumerate().skip(1) {
        closed_by_server(s, &format!("silent connection {i}")).await;
    }
    // established connections are never dropped for a newcomer: it is refused
    assert!(
        health_over_new_connection(&server).await.is_err(),
        "a fifth connection over a cap of four"
    );
    for c in &clients {
        common::assert_serving(c.clone(), "").await;
    }
    // a connection that ends gives its place back
    drop(clients.pop());
    let deadline = tokio::time::Instant::now() + ENDS;
    loop {
        if health_over_new_connection(&server).await.is_ok() {
            break;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "the closed connection's place was never given back"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hundreds_of_idle_handshakes_do_not_keep_a_client_from_health() {
    let server = start(tls_security(), false).await;
    let mut idle = vec![];
    for _ in 0..300 {
        idle.push(TcpStream::connect(server.addr).await.unwrap());
    }
    health_over_new_connection(&server)
        .await
        .expect("health past 300 idle handshakes");
    drop(idle);
    server.shutdown().await.unwrap();
}

/// A raw client whose requests carry `authorization: <header>` as given.
fn with_authorization(
    channel: tonic::transport::Channel,
    header: Option<&'static str>,
) -> neuropilot::grpc::proto::controller_client::ControllerClient<
    tonic::service::interceptor::InterceptedService<
        tonic::transport::Channel,
        impl tonic::service::Interceptor,
    >,
> {
    neuropilot::grpc::proto::controller_client::ControllerClient::with_interceptor(
        channel,
        move |mut req: tonic::Request<()>| {
            if let Some(h) = header {
                req.metadata_mut()
                    .insert("authorization", h.parse().unwrap());
            }
            Ok(req)
        },
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_bearer_scheme_is_matched_in_any_case() {
    let sec = Security {
        auth_token_file: Some(token_file("case-token")),
        ..Default::default()
    };
    let server = start(sec, false).await;
    let channel = Endpoint::from_shared(server.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let list = neuropilot::grpc::proto::ListSessionsRequest {};
    for header in [
        "Bearer case-token",
        "bearer case-token",
        "BEARER case-token",
        "bEaReR   case-token",
    ] {
        let r = with_authorization(channel.clone(), Some(header))
            .list_sessions(list)
            .await;
        assert!(r.is_ok(), "{header:?}: {r:?}");
    }
    for header in [
        "Bearer Case-Token",
        "Bearercase-token",
        "Basic case-token",
        "case-token",
    ] {
        let r = with_authorization(channel.clone(), Some(header))
            .list_sessions(list)
            .await;
        assert_eq!(r.unwrap_err().code(), Code::Unauthenticated, "{header:?}");
    }
    server.shutdown().await.unwrap();
}

#[test]
fn a_token_no_client_can_send_is_refused_at_start() {
    let dir = std::env::temp_dir().join(format!("np-token-chars-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let check = |name: &str, bytes: &[u8]| {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        neuropilot::grpc::security::token(&Security {
            auth_token_file: Some(path),
            ..Default::default()
        })
    };
    // visible ASCII, surrounding whitespace trimmed: accepted as it is
    let ok = check("ok", b"\n  A-z0-9._~+/=!#$%&'*^`|:;<>?@[]{}\"\\(),  \n").unwrap();
    assert_eq!(
        ok.as_deref(),
        Some("A-z0-9._~+/=!#$%&'*^`|:;<>?@[]{}\"\\(),")
    );
    // what a metadata value cannot carry, or carries ambiguously, is an error at start
    for (name, bytes) in [
        ("space", &b"two words"[..]),
        ("tab", b"two\twords"),
        ("control", b"to\x01ken"),
        ("delete", b"to\x7fken"),
        ("non-ascii", "tök".as_bytes()),
        ("not-utf8", b"\xff\xfeab"),
        ("long", &[b'a'; 4097][..]),
    ] {
        let e = check(name, bytes).expect_err(name);
        assert!(!e.to_string().is_empty());
    }
    assert!(check("max", &[b'a'; 4096]).is_ok());
}

/// The reflection services' list over `channel`, with `authorization` as given.
async fn reflection_list(
    channel: tonic::transport::Channel,
    header: Option<&'static str>,
    alpha: bool,
) -> Result<(), tonic::Status> {
    use tokio_stream::StreamExt;
    let auth = move |mut req: tonic::Request<()>| {
        if let Some(h) = header {
            req.metadata_mut()
                .insert("authorization", h.parse().unwrap());
        }
        Ok(req)
    };
    if alpha {
        use tonic_reflection::pb::v1alpha::{
            server_reflection_client::ServerReflectionClient,
            server_reflection_request::MessageRequest, ServerReflectionRequest,
        };
        let ask = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut replies = ServerReflectionClient::with_interceptor(channel, auth)
            .server_reflection_info(tokio_stream::iter(vec![ask]))
            .await?
            .into_inner();
        replies.next().await.expect("a reply")?;
    } else {
        use tonic_reflection::pb::v1::{
            server_reflection_client::ServerReflectionClient,
            server_reflection_request::MessageRequest, ServerReflectionRequest,
        };
        let ask = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut replies = ServerReflectionClient::with_interceptor(channel, auth)
            .server_reflection_info(tokio_stream::iter(vec![ask]))
            .await?
            .into_inner();
        replies.next().await.expect("a reply")?;
    }
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_needs_the_token() {
    let sec = Security {
        auth_token_file: Some(token_file("reflect")),
        ..Default::default()
    };
    let server = start(sec, false).await;
    let channel = Endpoint::from_shared(server.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    for alpha in [false, true] {
        for header in [None, Some("Bearer wrong")] {
            let e = reflection_list(channel.clone(), header, alpha)
                .await
                .expect_err("reflection without the token");
            assert_eq!(e.code(), Code::Unauthenticated, "alpha {alpha}, {header:?}");
        }
        reflection_list(channel.clone(), Some("Bearer reflect"), alpha)
            .await
            .unwrap();
    }
    server.shutdown().await.unwrap();
}

/// Runs `neuropilot serve` with `args` until it says where it serves (Ok, and it is then
/// stopped) or exits (Err with its stderr).
#[cfg(unix)]
fn serve_outcome(args: &[&str]) -> Result<(), String> {
    use std::io::BufRead;
    use std::process::{Command, Stdio};
    let mut child = Command::new(env!("CARGO_BIN_EXE_neuropilot"))
        .arg("serve")
        .args(args)
        .env("RUST_LOG", "neuropilot=info")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut seen = String::new();
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if line.contains("neuropilot serving") {
                let _ = tx.send(Ok(()));
                return;
            }
            seen.push_str(&line);
            seen.push('\n');
        }
        let _ = tx.send(Err(seen));
    });
    let outcome = rx.recv_timeout(ENDS).expect("serve starts or exits");
    if outcome.is_ok() {
        let _ = child.kill();
    }
    let _ = child.wait();
    outcome
}

#[cfg(unix)]
#[test]
fn serve_refuses_a_plaintext_token_beyond_loopback() {
    let token = token_file("plain-token");
    let token = token.to_str().unwrap();
    for listen in ["0.0.0.0:0", "[::]:0"] {
        let e = serve_outcome(&["--listen", listen, "--auth-token-file", token]).expect_err(listen);
        assert!(e.contains("--allow-plaintext-token"), "{listen}: {e}");
        serve_outcome(&[
            "--listen",
            listen,
            "--auth-token-file",
            token,
            "--allow-plaintext-token",
        ])
        .unwrap_or_else(|e| panic!("{listen} with --allow-plaintext-token: {e}"));
    }
    // on loopback, with TLS, or without a token: served
    for args in [
        &["--listen", "127.0.0.1:0", "--auth-token-file", token][..],
        &["--listen", "127.0.0.2:0", "--auth-token-file", token],
        &["--listen", "[::1]:0", "--auth-token-file", token],
        &["--listen", "0.0.0.0:0"],
    ] {
        serve_outcome(args).unwrap_or_else(|e| panic!("{args:?}: {e}"));
    }
    let cert = tls_dir().join("server.pem");
    let key = tls_dir().join("server.key");
    serve_outcome(&[
        "--listen",
        "0.0.0.0:0",
        "--auth-token-file",
        token,
        "--tls-cert",
        cert.to_str().unwrap(),
        "--tls-key",
        key.to_str().unwrap(),
    ])
    .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn start_fails_when_the_security_material_cannot_be_used() {
    let dir = std::env::temp_dir().join(format!("np-bad-material-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let not_pem = dir.join("not.pem");
    std::fs::write(&not_pem, "not a certificate\n").unwrap();
    let unsendable = dir.join("token");
    std::fs::write(&unsendable, "tök\n").unwrap();
    let missing = dir.join("missing");
    let cases = [
        (
            "a missing certificate",
            Security {
                tls_cert: Some(missing.clone()),
                ..tls_security()
            },
        ),
        (
            "a certificate file without a certificate",
            Security {
                tls_cert: Some(not_pem.clone()),
                ..tls_security()
            },
        ),
        (
            "a key file without a key",
            Security {
                tls_key: Some(not_pem.clone()),
                ..tls_security()
            },
        ),
        (
            "a key that is not the certificate's",
            Security {
                tls_key: Some(tls_dir().join("client.key")),
                ..tls_security()
            },
        ),
        (
            "a client CA file without a certificate",
            Security {
                tls_client_ca: Some(not_pem.clone()),
                ..tls_security()
            },
        ),
        (
            "a missing token file",
            Security {
                auth_token_file: Some(missing.clone()),
                ..Default::default()
            },
        ),
        (
            "a token no client can send",
            Security {
                auth_token_file: Some(unsendable.clone()),
                ..Default::default()
            },
        ),
    ];
    for (what, security) in cases {
        let mut config = ServiceConfig {
            security,
            ..Default::default()
        };
        config.telemetry.dashboard = Some("127.0.0.1:0".parse().unwrap());
        match RunningServer::start("127.0.0.1:0".parse().unwrap(), config, Arc::new(NoWeights))
            .await
        {
            Ok(s) => {
                let _ = s.shutdown().await;
                panic!("{what}: the server started");
            }
            Err(e) => assert!(!e.to_string().is_empty(), "{what}"),
        }
    }
}
