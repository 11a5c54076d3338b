//! Certificates for Zenoh's TLS transport: a deployment's own certificate authority and the
//! router's certificate, signed by it (what `cpml deploy init --tls` writes). Sessions verify
//! the router against the CA (`--tls-ca`); the router presents its certificate and key
//! (`--tls-cert`, `--tls-key`, or its config file). Identity stays with the user/password
//! login (`docs/security.md`): TLS adds confidentiality and the router's authenticity.

use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair, KeyUsagePurpose};

/// A certificate and its private key, PEM.
#[derive(Debug, Clone)]
pub struct Pem {
    /// The certificate.
    pub certificate: String,
    /// Its private key (keep it private: mode 600).
    pub private_key: String,
}

/// Why certificates could not be made.
#[derive(Debug, thiserror::Error)]
#[error("TLS certificates: {0}")]
pub struct CertificateError(#[from] rcgen::Error);

/// The CA's parameters; the same every time, so a router certificate made later is signed
/// under the same issuer name (with the same key, the same key identifier).
fn ca_params() -> Result<CertificateParams, CertificateError> {
    let mut params = CertificateParams::new(Vec::<String>::new())?;
    params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    params.distinguished_name.push(DnType::CommonName, "CPML deployment CA");
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    Ok(params)
}

/// A fresh certificate authority for a deployment.
pub fn new_ca() -> Result<Pem, CertificateError> {
    let key = KeyPair::generate()?;
    let certificate = ca_params()?.self_signed(&key)?;
    Ok(Pem { certificate: certificate.pem(), private_key: key.serialize_pem() })
}

/// The common name of every router certificate of a deployment: the routers of a mesh know
/// each other by it (`access`'s mesh subject), since a router that opens a link to another
/// authenticates to it, but not it to the opener, with a password.
pub const ROUTER_COMMON_NAME: &str = "CPML router";

/// A router certificate valid for `names` (the host names and IP addresses sessions connect
/// to: the router's, and those of any TCP proxy in front of it), signed by `ca`.
pub fn router_certificate(ca: &Pem, names: &[String]) -> Result<Pem, CertificateError> {
    let issuer = Issuer::new(ca_params()?, KeyPair::from_pem(&ca.private_key)?);
    let mut params = CertificateParams::new(names.to_vec())?;
    params.distinguished_name.push(DnType::CommonName, ROUTER_COMMON_NAME);
    let key = KeyPair::generate()?;
    let certificate = params.signed_by(&key, &issuer)?;
    Ok(Pem { certificate: certificate.pem(), private_key: key.serialize_pem() })
}
