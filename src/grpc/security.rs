//! TLS (rustls through tonic, mutual with a client CA) and the bearer token: every RPC but
//! `grpc.health.v1` needs `authorization: Bearer <token>` when the server has one, else
//! UNAUTHENTICATED.

use crate::service::config::Security;
use std::path::Path;
use std::sync::Arc;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};
use tonic::{Request, Status};

/// Why the security settings could not be used.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The system error.
        source: std::io::Error,
    },
    /// The token file is empty (after trimming whitespace).
    #[error("{0}: the token file is empty")]
    EmptyToken(String),
}

fn read(path: &Path) -> Result<Vec<u8>, SecurityError> {
    std::fs::read(path).map_err(|source| SecurityError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// The TLS settings of `s`, when it has a certificate and key.
pub fn tls(s: &Security) -> Result<Option<ServerTlsConfig>, SecurityError> {
    let (Some(cert), Some(key)) = (&s.tls_cert, &s.tls_key) else {
        return Ok(None);
    };
    let mut tls = ServerTlsConfig::new().identity(Identity::from_pem(read(cert)?, read(key)?));
    if let Some(ca) = &s.tls_client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read(ca)?));
    }
    Ok(Some(tls))
}

/// The bearer token of `s`, when it has a token file.
pub fn token(s: &Security) -> Result<Option<Arc<str>>, SecurityError> {
    let Some(path) = &s.auth_token_file else {
        return Ok(None);
    };
    let text = String::from_utf8_lossy(&read(path)?).trim().to_string();
    if text.is_empty() {
        return Err(SecurityError::EmptyToken(path.display().to_string()));
    }
    Ok(Some(text.into()))
}

/// True when `header` (the `authorization` value) carries `token`, compared in constant time.
pub fn bearer_matches(header: Option<&str>, token: &str) -> bool {
    let Some(given) = header.and_then(|h| h.strip_prefix("Bearer ")) else {
        return false;
    };
    let (a, b) = (given.trim().as_bytes(), token.as_bytes());
    // constant time in the token's length: no early exit on the first differing byte
    let mut diff = a.len() ^ b.len();
    for (i, &x) in b.iter().enumerate() {
        diff |= usize::from(x ^ a.get(i).copied().unwrap_or(0));
    }
    diff == 0
}

/// Checks the bearer token of every request (none set: every request passes).
#[derive(Debug, Clone, Default)]
pub struct Bearer {
    /// The token requests must carry.
    pub token: Option<Arc<str>>,
}

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else {
            return Ok(req);
        };
        let header = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        if bearer_matches(header, token) {
            Ok(req)
        } else {
            Err(Status::unauthenticated(
                "this server needs `authorization: Bearer <token>`",
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_token_passes() {
        assert!(bearer_matches(Some("Bearer s3cret"), "s3cret"));
        for bad in [
            None,
            Some("s3cret"),
            Some("Bearer s3cre"),
            Some("Bearer s3cret!"),
            Some("Basic s3cret"),
            Some("Bearer "),
        ] {
            assert!(!bearer_matches(bad, "s3cret"), "{bad:?}");
        }
    }
}
