//! TLS configurations from PEM files (rustls, ring provider): the HTTPS server's
//! (`[server.tls]`) and the PACS client's (`[pacs.tls]`). Files are read at start, so a missing
//! or unreadable certificate stops `serve` with its path instead of failing later.
use crate::config::TlsFiles;
use crate::pacs::config::PacsTls;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use std::path::Path;
use std::sync::Arc;

/// ring's provider, named rather than left to the process default so that no other crate's
/// features can change it. rustls deprecates it for having no post-quantum key exchange
/// (aws-lc-rs has one but needs cmake and a C toolchain to build).
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

fn certs(path: &Path) -> Result<Vec<CertificateDer<'static>>, String> {
    let certs: Vec<_> = CertificateDer::pem_file_iter(path)
        .map_err(|e| format!("{}: {e}", path.display()))?
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    if certs.is_empty() {
        return Err(format!("{}: no certificate in the file", path.display()));
    }
    Ok(certs)
}

fn key(path: &Path) -> Result<PrivateKeyDer<'static>, String> {
    PrivateKeyDer::from_pem_file(path).map_err(|e| format!("{}: {e}", path.display()))
}

/// The HTTPS server's configuration (HTTP/1.1 and HTTP/2 by ALPN).
pub fn server_config(files: &TlsFiles) -> Result<rustls::ServerConfig, String> {
    let mut cfg = rustls::ServerConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_no_client_auth()
        .with_single_cert(certs(&files.cert)?, key(&files.key)?)
        .map_err(|e| format!("[server.tls]: {e}"))?;
    cfg.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(cfg)
}

/// The PACS client's configuration: the PACS's certificate checked against `ca`, this server's
/// certificate offered when configured.
pub fn client_config(t: &PacsTls) -> Result<rustls::ClientConfig, String> {
    let mut roots = rustls::RootCertStore::empty();
    for c in certs(&t.ca)? {
        roots
            .add(c)
            .map_err(|e| format!("{}: {e}", t.ca.display()))?;
    }
    let builder = rustls::ClientConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_root_certificates(roots);
    match (&t.cert, &t.key) {
        (Some(c), Some(k)) => builder
            .with_client_auth_cert(certs(c)?, key(k)?)
            .map_err(|e| format!("[pacs.tls]: {e}")),
        _ => Ok(builder.with_no_client_auth()),
    }
}
