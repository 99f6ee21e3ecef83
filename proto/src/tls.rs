//! TLS for both binaries, with rustls (tonic's `tls-ring`): the learner's
//! certificate and key, and optionally the CA its clients' certificates
//! must be signed by (mutual TLS); an actor's trusted CA (default: the
//! system's roots) and optionally its own certificate and key. PEM files
//! are read here and checked by building the configuration once, so a bad
//! file is an error naming its flag before anything listens or connects.

use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, Server, ServerTlsConfig};

/// A TLS file that cannot be used, naming its flag and the file.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// The file cannot be read.
    #[error("{flag} {}: {source}", file.display())]
    Read {
        /// The flag, e.g. `--tls-cert`.
        flag: &'static str,
        /// The file.
        file: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The files do not make a TLS configuration (not PEM, a key that does
    /// not match its certificate, …).
    #[error("{flags}: {message}")]
    Config {
        /// The flags involved, e.g. `--tls-cert/--tls-key`.
        flags: &'static str,
        /// tonic's / rustls' message.
        message: String,
    },
}

fn read(flag: &'static str, file: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(file).map_err(|source| TlsError::Read {
        flag,
        file: file.to_path_buf(),
        source,
    })
}

/// `learner serve --tls-cert --tls-key [--tls-client-ca]`: its TLS
/// configuration, the TLS handshake bounded by `handshake_timeout`; with a
/// client CA, clients must present a certificate it signed.
pub fn server_tls(
    cert: &Path,
    key: &Path,
    client_ca: Option<&Path>,
    handshake_timeout: Duration,
) -> Result<ServerTlsConfig, TlsError> {
    let identity = Identity::from_pem(read("--tls-cert", cert)?, read("--tls-key", key)?);
    let mut config = ServerTlsConfig::new()
        .identity(identity)
        .timeout(handshake_timeout);
    if let Some(ca) = client_ca {
        config = config.client_ca_root(Certificate::from_pem(read("--tls-client-ca", ca)?));
    }
    // Built once here so a bad certificate or key is named now.
    Server::builder()
        .tls_config(config.clone())
        .map_err(|e| TlsError::Config {
            flags: "--tls-cert/--tls-key/--tls-client-ca",
            message: error_chain(&e),
        })?;
    Ok(config)
}

/// `actor --tls-ca [--tls-cert --tls-key]`: the client's TLS configuration
/// for `url` (trusting `ca`, or the system's roots without it).
pub fn client_tls(
    url: &str,
    ca: Option<&Path>,
    identity: Option<(&Path, &Path)>,
) -> Result<ClientTlsConfig, TlsError> {
    let mut config = ClientTlsConfig::new();
    config = match ca {
        Some(ca) => config.ca_certificate(Certificate::from_pem(read("--tls-ca", ca)?)),
        None => config.with_native_roots(),
    };
    if let Some((cert, key)) = identity {
        config = config.identity(Identity::from_pem(
            read("--tls-cert", cert)?,
            read("--tls-key", key)?,
        ));
    }
    Endpoint::from_shared(url.to_owned())
        .and_then(|e| e.tls_config(config.clone()))
        .map_err(|e| TlsError::Config {
            flags: "--tls-ca/--tls-cert/--tls-key",
            message: error_chain(&e),
        })?;
    Ok(config)
}

/// An error and its sources, joined (tonic's transport errors keep the
/// cause in the chain).
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}
