//! A run's secrets directory (ARCHITECTURE.md "Security"): a certificate authority, a
//! certificate and a password per process, and the learner's user dictionary. `comix secrets`
//! makes one for a cluster on several machines; the local cluster makes one per run.
//!
//! Files (keys and passwords readable by the owner only):
//!
//! | file | what |
//! |---|---|
//! | `ca.pem`, `ca.key` | the CA every certificate is signed by |
//! | `learner.pem`, `learner.key` | the learner's (router's) certificate, for the hosts given |
//! | `actor-<k>.pem`, `.key`, `.password` | actor k's certificate and password |
//! | `viewer.pem`, `.key`, `.password` | the read-only tools' |
//! | `users.txt` | `user:password` lines the learner checks clients against |
//!
//! Certificates are made with rcgen (ECDSA P-256); a machine that runs actors needs `ca.pem`
//! and that actor's three files.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use proto::RunId;
use proto::security::{Credentials, Security, TlsFiles, VIEWER_USER, acl, actor_user};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

use crate::BusError;

/// The learner's user dictionary in a secrets directory.
pub const USERS_FILE: &str = "users.txt";

fn io_err(what: &Path, e: impl std::fmt::Display) -> BusError {
    BusError::Secrets {
        message: format!("{}: {e}", what.display()),
    }
}

/// A secrets directory on disk.
#[derive(Clone, Debug)]
pub struct Secrets {
    dir: PathBuf,
}

impl Secrets {
    /// Make a fresh secrets directory `dir` (created; existing files of the same names are
    /// replaced) for `actors` actors (ids `0..actors`) and a learner reachable as `hosts`
    /// (`127.0.0.1` and `localhost` are always included).
    pub fn generate(dir: &Path, actors: u32, hosts: &[String]) -> Result<Self, BusError> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let cert_err = |e: rcgen::Error| BusError::Secrets {
            message: format!("making a certificate: {e}"),
        };
        let ca_key = KeyPair::generate().map_err(cert_err)?;
        let mut ca = CertificateParams::new(Vec::<String>::new()).map_err(cert_err)?;
        ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        ca.distinguished_name
            .push(DnType::CommonName, "comix run CA");
        ca.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        let ca_cert = ca.self_signed(&ca_key).map_err(cert_err)?;
        write_file(&dir.join("ca.pem"), ca_cert.pem().as_bytes(), false)?;
        write_file(&dir.join("ca.key"), ca_key.serialize_pem().as_bytes(), true)?;
        let issuer = Issuer::new(ca, ca_key);
        let mut names = vec!["127.0.0.1".to_string(), "localhost".to_string()];
        names.extend(
            hosts
                .iter()
                .filter(|h| !names.contains(h))
                .cloned()
                .collect::<Vec<_>>(),
        );
        let leaf = |name: &str, sans: Vec<String>| -> Result<(), BusError> {
            let key = KeyPair::generate().map_err(cert_err)?;
            let mut p = CertificateParams::new(sans).map_err(cert_err)?;
            p.distinguished_name.push(DnType::CommonName, name);
            p.extended_key_usages = vec![
                ExtendedKeyUsagePurpose::ServerAuth,
                ExtendedKeyUsagePurpose::ClientAuth,
            ];
            let cert = p.signed_by(&key, &issuer).map_err(cert_err)?;
            write_file(
                &dir.join(format!("{name}.pem")),
                cert.pem().as_bytes(),
                false,
            )?;
            write_file(
                &dir.join(format!("{name}.key")),
                key.serialize_pem().as_bytes(),
                true,
            )
        };
        leaf("learner", names)?;
        let mut users = String::new();
        let clients: Vec<String> = (0..actors)
            .map(actor_user)
            .chain([VIEWER_USER.to_string()])
            .collect();
        for user in &clients {
            leaf(user, vec![user.clone()])?;
            let password = random_password(dir)?;
            write_file(
                &dir.join(format!("{user}.password")),
                password.as_bytes(),
                true,
            )?;
            users.push_str(&format!("{user}:{password}\n"));
        }
        write_file(&dir.join(USERS_FILE), users.as_bytes(), true)?;
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    /// An existing secrets directory (it must hold `ca.pem`).
    pub fn open(dir: &Path) -> Result<Self, BusError> {
        let ca = dir.join("ca.pem");
        if !ca.is_file() {
            return Err(io_err(
                &ca,
                "missing: not a secrets directory (make one with `comix secrets`)",
            ));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn tls(&self, name: &str) -> Result<TlsFiles, BusError> {
        let files = TlsFiles {
            ca: self.dir.join("ca.pem"),
            cert: self.dir.join(format!("{name}.pem")),
            key: self.dir.join(format!("{name}.key")),
        };
        for f in [&files.cert, &files.key] {
            if !f.is_file() {
                return Err(io_err(f, "missing"));
            }
        }
        Ok(files)
    }

    /// The learner's side for run `run`: its certificate when `tls`, the user dictionary, and
    /// the ACL for the actors the dictionary names.
    pub fn learner(&self, run: &RunId, tls: bool) -> Result<Security, BusError> {
        let users = self.dir.join(USERS_FILE);
        let text = std::fs::read_to_string(&users).map_err(|e| io_err(&users, e))?;
        let actors: Vec<u32> = text
            .lines()
            .filter_map(|l| l.split_once(':'))
            .filter_map(|(u, _)| u.trim().strip_prefix("actor-")?.parse().ok())
            .collect();
        Ok(Security {
            tls: tls.then(|| self.tls("learner")).transpose()?,
            auth: Some(Credentials::Dictionary(users)),
            acl: Some(acl(run, &actors)),
        })
    }

    /// A client's side: `user` (`actor-<k>` or `viewer`) with its password, and its
    /// certificate when `tls`.
    pub fn client(&self, user: &str, tls: bool) -> Result<Security, BusError> {
        let file = self.dir.join(format!("{user}.password"));
        let password = std::fs::read_to_string(&file)
            .map_err(|e| io_err(&file, e))?
            .trim()
            .to_string();
        Ok(Security {
            tls: tls.then(|| self.tls(user)).transpose()?,
            auth: Some(Credentials::User {
                user: user.to_string(),
                password,
            }),
            acl: None,
        })
    }
}

/// 24 random bytes from the OS, hex.
fn random_password(dir: &Path) -> Result<String, BusError> {
    let src = Path::new("/dev/urandom");
    let mut bytes = [0u8; 24];
    std::fs::File::open(src)
        .and_then(|mut f| f.read_exact(&mut bytes))
        .map_err(|e| io_err(src, format!("{e} (making a password in {})", dir.display())))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Write `bytes` to `path`; `private`: readable by the owner only (0600).
fn write_file(path: &Path, bytes: &[u8], private: bool) -> Result<(), BusError> {
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(if private { 0o600 } else { 0o644 });
    }
    let mut f = opts.open(path).map_err(|e| io_err(path, e))?;
    f.write_all(bytes).map_err(|e| io_err(path, e))
}
