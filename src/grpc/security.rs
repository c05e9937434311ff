//! TLS (rustls, mutual with a client CA) and the bearer token: every RPC but `grpc.health.v1`
//! needs `authorization: Bearer <token>` when the server has one, else UNAUTHENTICATED.
//!
//! Everything here is read and checked when the server starts, so a server that starts can serve:
//! a certificate that does not parse, a key that does not fit it, or a token no client can send
//! is an error then, not a server that refuses every client later.

use crate::service::config::Security;
use std::net::{IpAddr, SocketAddr};
use std::path::Path;
use std::sync::Arc;
use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tonic::{Request, Status};

/// The longest token accepted: it travels in every request's metadata, and the server takes at
/// most 16 KiB of headers per request (hyper's default), so a longer one would leave little
/// room for the rest.
pub const MAX_TOKEN_BYTES: usize = 4096;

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
    /// The token holds what no client can send in `authorization: Bearer <token>`.
    #[error("{path}: {why}")]
    TokenCharacters {
        /// The token file.
        path: String,
        /// What is wrong (never the token itself).
        why: String,
    },
    /// A PEM file holds no certificate or key that parses, or they do not fit together.
    #[error("{path}: {why}")]
    Pem {
        /// The file.
        path: String,
        /// Why it cannot be used.
        why: String,
    },
    /// A token without TLS on an address other hosts reach: it would travel in clear.
    #[error(
        "a bearer token without TLS on {addr} (not a loopback address) would travel in clear: \
         add --tls-cert and --tls-key, listen on loopback, or pass --allow-plaintext-token"
    )]
    PlaintextToken {
        /// The listening address.
        addr: SocketAddr,
    },
}

fn read(path: &Path) -> Result<Vec<u8>, SecurityError> {
    std::fs::read(path).map_err(|source| SecurityError::Io {
        path: path.display().to_string(),
        source,
    })
}

fn pem_error(path: &Path, why: impl std::fmt::Display) -> SecurityError {
    SecurityError::Pem {
        path: path.display().to_string(),
        why: why.to_string(),
    }
}

fn certificates(path: &Path) -> Result<Vec<CertificateDer<'static>>, SecurityError> {
    let certs = CertificateDer::pem_slice_iter(&read(path)?)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| pem_error(path, e))?;
    if certs.is_empty() {
        return Err(pem_error(path, "no PEM certificate in the file"));
    }
    Ok(certs)
}

/// The process's crypto provider when an embedder installed one, else ring: the provider this
/// crate builds (tonic's `tls-ring`), which rustls 0.23.48 marks deprecated for lacking
/// post-quantum key exchange; the alternative, aws-lc, is a large C build.
fn crypto_provider() -> Arc<rustls::crypto::CryptoProvider> {
    rustls::crypto::CryptoProvider::get_default()
        .cloned()
        .unwrap_or_else(|| {
            #[allow(deprecated)]
            let ring = rustls::crypto::ring::default_provider();
            Arc::new(ring)
        })
}

/// The TLS settings of `s` (rustls, HTTP/2 by ALPN), when it has a certificate and key: the files
/// read and parsed, the key checked against the certificate.
pub fn tls(s: &Security) -> Result<Option<Arc<rustls::ServerConfig>>, SecurityError> {
    let (Some(cert_path), Some(key_path)) = (&s.tls_cert, &s.tls_key) else {
        return Ok(None);
    };
    let certs = certificates(cert_path)?;
    let key = PrivateKeyDer::from_pem_slice(&read(key_path)?)
        .map_err(|e| pem_error(key_path, format!("no usable private key: {e}")))?;
    let provider = crypto_provider();
    let builder = rustls::ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .map_err(|e| pem_error(cert_path, e))?;
    let builder = match &s.tls_client_ca {
        None => builder.with_no_client_auth(),
        Some(ca_path) => {
            let mut roots = rustls::RootCertStore::empty();
            for ca in certificates(ca_path)? {
                roots.add(ca).map_err(|e| pem_error(ca_path, e))?;
            }
            let verifier =
                rustls::server::WebPkiClientVerifier::builder_with_provider(roots.into(), provider)
                    .build()
                    .map_err(|e| pem_error(ca_path, e))?;
            builder.with_client_cert_verifier(verifier)
        }
    };
    // with_single_cert checks that the key is the certificate's
    let mut config = builder
        .with_single_cert(certs, key)
        .map_err(|e| pem_error(key_path, e))?;
    config.alpn_protocols = vec![b"h2".to_vec()];
    Ok(Some(Arc::new(config)))
}

/// The bearer token of `s`, when it has a token file: its content with surrounding whitespace
/// trimmed, which must be UTF-8 and consist of visible ASCII (`!` to `~`, the characters every
/// client can put in a metadata value unchanged), at most [`MAX_TOKEN_BYTES`] long.
pub fn token(s: &Security) -> Result<Option<Arc<str>>, SecurityError> {
    let Some(path) = &s.auth_token_file else {
        return Ok(None);
    };
    let bad = |why: String| SecurityError::TokenCharacters {
        path: path.display().to_string(),
        why,
    };
    let bytes = read(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| bad(format!("the token file is not UTF-8 ({e})")))?
        .trim();
    if text.is_empty() {
        return Err(SecurityError::EmptyToken(path.display().to_string()));
    }
    if text.len() > MAX_TOKEN_BYTES {
        return Err(bad(format!(
            "the token has {} bytes, more than the {MAX_TOKEN_BYTES} a request's metadata can \
             carry with room to spare",
            text.len()
        )));
    }
    // the character is named by its position and class only: the log must not show the token
    if let Some((at, c)) = text.char_indices().find(|(_, c)| !matches!(c, '!'..='~')) {
        let class = match c {
            ' ' | '\t' => "whitespace",
            c if c.is_control() => "a control character",
            _ => "a character outside ASCII",
        };
        return Err(bad(format!(
            "the token has {class} at byte {at}: a token is visible ASCII (`!` to `~`), \
             which every client can send in `authorization: Bearer <token>`"
        )));
    }
    Ok(Some(text.into()))
}

/// The security material of a server, read and checked: its TLS settings and its token.
#[derive(Debug, Clone, Default)]
pub struct Material {
    /// TLS, when the server has a certificate.
    pub tls: Option<Arc<rustls::ServerConfig>>,
    /// The bearer token requests must carry.
    pub token: Option<Arc<str>>,
}

impl Material {
    /// Reads and checks every file `s` names ([`tls`], [`token`]).
    pub fn load(s: &Security) -> Result<Self, SecurityError> {
        Ok(Material {
            tls: tls(s)?,
            token: token(s)?,
        })
    }
}

/// True when other hosts can reach `ip`: anything but 127.0.0.0/8 and ::1 (and ::1's IPv4-mapped
/// form of 127.0.0.0/8); the unspecified addresses 0.0.0.0 and :: listen on every interface.
pub fn reachable_from_other_hosts(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V4(v4) => !v4.is_loopback(),
        IpAddr::V6(v6) => {
            !(v6.is_loopback() || v6.to_ipv4_mapped().is_some_and(|v4| v4.is_loopback()))
        }
    }
}

/// Refuses a token without TLS on an address other hosts reach, unless `allow_plaintext_token`:
/// the token would cross the network in clear, so anyone on the path could take it.
pub fn check_plaintext_token(
    addr: SocketAddr,
    s: &Security,
    allow_plaintext_token: bool,
) -> Result<(), SecurityError> {
    let in_clear = s.auth_token_file.is_some() && s.tls_cert.is_none();
    if in_clear && reachable_from_other_hosts(addr.ip()) && !allow_plaintext_token {
        return Err(SecurityError::PlaintextToken { addr });
    }
    Ok(())
}

/// True when `header` (the `authorization` value) carries `token`: the scheme `Bearer` in any
/// case (auth schemes are case-insensitive, RFC 9110 §11.1), one or more spaces, then the token,
/// compared in constant time.
pub fn bearer_matches(header: Option<&str>, token: &str) -> bool {
    let Some((scheme, given)) = header.and_then(|h| h.trim().split_once(' ')) else {
        return false;
    };
    if !scheme.eq_ignore_ascii_case("bearer") {
        return false;
    }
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
        for good in [
            "Bearer s3cret",
            "bearer s3cret",
            "BEARER  s3cret",
            "BeArEr s3cret ",
        ] {
            assert!(bearer_matches(Some(good), "s3cret"), "{good:?}");
        }
        for bad in [
            None,
            Some("s3cret"),
            Some("Bearer s3cre"),
            Some("Bearer s3cret!"),
            Some("Basic s3cret"),
            Some("Bearer "),
            Some("Bearer S3CRET"),
            Some("Bearers3cret"),
            Some("Bearer\ts3cret"),
        ] {
            assert!(!bearer_matches(bad, "s3cret"), "{bad:?}");
        }
    }

    #[test]
    fn loopback_is_127_slash_8_and_colon_colon_1() {
        for local in ["127.0.0.1", "127.255.0.9", "::1", "::ffff:127.0.0.1"] {
            assert!(
                !reachable_from_other_hosts(local.parse().unwrap()),
                "{local}"
            );
        }
        for open in [
            "0.0.0.0",
            "::",
            "10.0.0.1",
            "192.168.1.2",
            "::ffff:10.0.0.1",
            "fe80::1",
        ] {
            assert!(reachable_from_other_hosts(open.parse().unwrap()), "{open}");
        }
    }
}
