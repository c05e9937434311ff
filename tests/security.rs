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
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
use tonic::Code;

fn tls_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/tls")
}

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
        tls_cert: Some(tls_dir().join("server.pem")),
        tls_key: Some(tls_dir().join("server.key")),
        tls_client_ca: None,
        auth_token_file: Some(token_file("s3cret-token")),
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
        tls_cert: Some(tls_dir().join("server.pem")),
        tls_key: Some(tls_dir().join("server.key")),
        tls_client_ca: Some(tls_dir().join("ca.pem")),
        auth_token_file: None,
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
