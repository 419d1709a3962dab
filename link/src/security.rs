//! The secure link: QUIC — TLS 1.3 — with mutual authentication on every Zenoh link of a
//! pair, and Zenoh access control, deny by default, keyed on the certificates' common names.
//! (Zenoh 1.10's `tls` link is not used: it reads and writes one rustls stream from two tasks
//! at once, eclipse-zenoh/zenoh#2557, which corrupted memory here within seconds at the
//! nodes' message rate.) One CA per pair signs one certificate per role:
//!
//! - `master` may put on `…/master_to_slave` (and `…/estop`), and receives `…/slave_to_master`;
//! - `slave` may put on `…/slave_to_master`, and receives `…/master_to_slave`;
//! - `observer` may only subscribe: it receives both streams and may put on nothing;
//! - `router` (`teleop router --secure`) forwards the pair's keys both ways; it applies the
//!   same rules to the nodes it serves, so a node's role still bounds what it may put.
//!
//! `teleop certs` writes the folder ([`generate`], [`write`]); a node given it (`--secure DIR`
//! or `[link.security] dir`) uses `DIR/ca.pem` and its role's `DIR/ROLE-cert.pem` /
//! `DIR/ROLE-key.pem` for both its listening and its connecting side, accepts only QUIC
//! links, and applies [`access_control`]. A peer without a certificate from the pair's CA cannot open
//! a link; a peer with one can do only what its role's rules allow.

use std::path::{Path, PathBuf};

use teleop_common::config::{LinkParams, SecurityParams};
use teleop_common::exit::{io_message, CliError, CliResult};

/// The roles a pair's CA certifies.
pub const ROLES: [&str; 4] = ["master", "slave", "observer", "router"];

/// The common name of `role`'s certificate in `pair` (what access control matches on).
pub fn common_name(pair: &str, role: &str) -> String {
    format!("teleop-{pair}-{role}")
}

/// The files of a pair's folder for `role`: the CA certificate, the role's certificate and key.
pub fn files(dir: &Path, role: &str) -> (PathBuf, PathBuf, PathBuf) {
    (
        dir.join("ca.pem"),
        dir.join(format!("{role}-cert.pem")),
        dir.join(format!("{role}-key.pem")),
    )
}

/// A pair's CA and one certificate and key per role, PEM-encoded.
pub struct PairCerts {
    pub ca_pem: String,
    /// (role, certificate, private key).
    pub roles: Vec<(String, String, String)>,
}

/// A new CA for `pair` and a certificate per role signed by it, valid for `days` days, naming
/// `hosts` (DNS names or IP addresses) as subject alternative names so that a peer that
/// checks names (`[link.security] verify_name = true`) can verify them.
pub fn generate(pair: &str, hosts: &[String], days: u32) -> Result<PairCerts, String> {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer,
        KeyPair, KeyUsagePurpose,
    };
    let e = |what: &str, err: rcgen::Error| format!("{what}: {err}");
    let now = time_now();
    let until = now + std::time::Duration::from_secs(u64::from(days) * 86_400);
    let validity = |p: &mut CertificateParams| {
        p.not_before = now.into();
        p.not_after = until.into();
    };
    let ca_key = KeyPair::generate().map_err(|x| e("CA key", x))?;
    let mut ca = CertificateParams::new(Vec::<String>::new()).map_err(|x| e("CA", x))?;
    ca.distinguished_name
        .push(DnType::CommonName, format!("teleop {pair} CA"));
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    validity(&mut ca);
    let ca_cert = ca.self_signed(&ca_key).map_err(|x| e("CA", x))?;
    let issuer = Issuer::new(ca, ca_key);
    let mut roles = vec![];
    for role in ROLES {
        let key = KeyPair::generate().map_err(|x| e(role, x))?;
        let mut p = CertificateParams::new(hosts.to_vec()).map_err(|x| e(role, x))?;
        p.distinguished_name
            .push(DnType::CommonName, common_name(pair, role));
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        // Every node both listens and connects: its certificate serves both ends.
        p.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        validity(&mut p);
        let cert = p.signed_by(&key, &issuer).map_err(|x| e(role, x))?;
        roles.push((role.to_string(), cert.pem(), key.serialize_pem()));
    }
    Ok(PairCerts {
        ca_pem: ca_cert.pem(),
        roles,
    })
}

fn time_now() -> std::time::SystemTime {
    std::time::SystemTime::now()
}

/// Writes a pair's folder: `ca.pem`, `ROLE-cert.pem`, `ROLE-key.pem` (keys readable by the
/// owner only). Every file is written to a temporary file and renamed into place, and an
/// existing file is an error unless `force`, so a folder is never left half-replaced.
pub fn write(dir: &Path, certs: &PairCerts, force: bool) -> CliResult<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)
        .map_err(|e| CliError::bad_input(format!("{}: {e}", dir.display())))?;
    let mut out: Vec<(PathBuf, &str, bool)> = vec![(dir.join("ca.pem"), &certs.ca_pem, false)];
    for (role, cert, key) in &certs.roles {
        let (_, c, k) = files(dir, role);
        out.push((c, cert, false));
        out.push((k, key, true));
    }
    if !force {
        if let Some((p, _, _)) = out.iter().find(|(p, _, _)| p.exists()) {
            return Err(CliError::bad_input(format!(
                "{} exists (use --force to replace the pair's certificates)",
                p.display()
            )));
        }
    }
    // Every target checked and every new file written before any is replaced: a failure
    // leaves the folder as it was, not a pair of mismatched halves.
    if let Some((p, _, _)) = out
        .iter()
        .find(|(p, _, _)| std::fs::symlink_metadata(p).is_ok_and(|m| !m.is_file()))
    {
        return Err(CliError::bad_input(format!(
            "{}: exists and is not a file; nothing was replaced",
            p.display()
        )));
    }
    let mut staged = Vec::new();
    for (path, text, secret) in &out {
        staged.push((stage_file(path, text.as_bytes(), *secret)?, path));
    }
    for (tmp, path) in staged {
        tmp.persist(path).map_err(|e| {
            CliError::failure(format!("{}: {}", path.display(), io_message(&e.error)))
        })?;
    }
    Ok(out.into_iter().map(|(p, _, _)| p).collect())
}

/// `bytes` in a synced temporary file beside `path`, to rename over it.
fn stage_file(path: &Path, bytes: &[u8], secret: bool) -> CliResult<tempfile::NamedTempFile> {
    use std::io::Write;
    let fail =
        |e: std::io::Error| CliError::failure(format!("{}: {}", path.display(), io_message(&e)));
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(fail)?;
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = if secret { 0o600 } else { 0o644 };
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(mode))
            .map_err(fail)?;
    }
    tmp.write_all(bytes).map_err(fail)?;
    tmp.as_file().sync_all().map_err(fail)?;
    Ok(tmp)
}

/// The Zenoh settings of the secure link for a node of `role`, as (key, JSON5 value) pairs to
/// insert into its configuration; the error names a missing file.
pub fn zenoh_settings(
    sec: &SecurityParams,
    link: &LinkParams,
    role: &str,
) -> Result<Vec<(String, String)>, String> {
    let dir = Path::new(&sec.dir);
    let (ca, cert, key) = files(dir, role);
    for f in [&ca, &cert, &key] {
        if !f.is_file() {
            return Err(format!(
                "{}: not found (make the pair's folder with `teleop certs --pair {} --output {}`)",
                f.display(),
                link.pair,
                dir.display()
            ));
        }
    }
    check_files(&ca, &cert, &key)?;
    let expected = common_name(&link.pair, role);
    if sec.access_control {
        // Access control matches on the common name: another pair's certificate would only
        // be refused by the peer, with nothing said here.
        let found = certificate_common_name(&cert)?;
        if found != expected {
            return Err(format!(
                "{}: a certificate of {found}, not of {expected} (this {role} in pair {:?}; \
                 make that pair's folder with `teleop certs --pair {} --output DIR`)",
                cert.display(),
                link.pair,
                link.pair
            ));
        }
    }
    let s = |p: &Path| serde_json::to_string(&p.display().to_string()).unwrap_or_default();
    let mut out = vec![
        (
            "transport/link/protocols".to_string(),
            r#"["quic"]"#.to_string(),
        ),
        ("transport/link/tls/root_ca_certificate".into(), s(&ca)),
        ("transport/link/tls/listen_certificate".into(), s(&cert)),
        ("transport/link/tls/listen_private_key".into(), s(&key)),
        ("transport/link/tls/connect_certificate".into(), s(&cert)),
        ("transport/link/tls/connect_private_key".into(), s(&key)),
        ("transport/link/tls/enable_mtls".into(), "true".into()),
        (
            "transport/link/tls/verify_name_on_connect".into(),
            sec.verify_name.to_string(),
        ),
    ];
    if sec.access_control {
        out.push(("access_control".into(), access_control(link)));
    }
    Ok(out)
}

/// Whether each file holds what it should (a certificate, a private key), naming the one that
/// does not: Zenoh's own error names neither.
fn check_files(ca: &Path, cert: &Path, key: &Path) -> Result<(), String> {
    for (path, label, what) in [
        (ca, "CERTIFICATE", "the CA's certificate"),
        (cert, "CERTIFICATE", "a certificate"),
        (key, "PRIVATE KEY", "a private key"),
    ] {
        let bytes =
            std::fs::read(path).map_err(|e| format!("{}: {}", path.display(), io_message(&e)))?;
        let found = x509_parser::pem::Pem::iter_from_buffer(&bytes)
            .any(|p| p.is_ok_and(|p| p.label.ends_with(label)));
        if !found {
            return Err(format!(
                "{}: holds no PEM block `{label}` ({what} was expected here)",
                path.display()
            ));
        }
    }
    Ok(())
}

/// The common name of the first certificate in a PEM file.
pub fn certificate_common_name(path: &Path) -> Result<String, String> {
    let bytes =
        std::fs::read(path).map_err(|e| format!("{}: {}", path.display(), io_message(&e)))?;
    let bad = |why: String| format!("{}: {why}", path.display());
    let (_, pem) = x509_parser::pem::parse_x509_pem(&bytes)
        .map_err(|e| bad(format!("not a PEM certificate ({e})")))?;
    let cert = pem
        .parse_x509()
        .map_err(|e| bad(format!("not an X.509 certificate ({e})")))?;
    let cn = cert
        .subject()
        .iter_common_name()
        .next()
        .and_then(|cn| cn.as_str().ok())
        .ok_or_else(|| bad("the certificate names no common name".into()))?;
    Ok(cn.to_string())
}

/// The pair's access-control rules, deny by default (the same on every node of the pair).
/// A rule's flow is seen from the node applying it: `ingress` is what the remote subject sends
/// us, `egress` what we send it.
pub fn access_control(link: &LinkParams) -> String {
    let key = |leaf: &str| link.key(leaf);
    let (m2s, s2m, estop, alive) = (
        key("master_to_slave"),
        key("slave_to_master"),
        key("estop"),
        key("alive/*"),
    );
    let rule = |id: &str, messages: &[&str], flows: &[&str], keys: &[&str]| {
        serde_json::json!({"id": id, "messages": messages, "flows": flows,
            "key_exprs": keys, "permission": "allow"})
    };
    let rules = vec![
        rule("m2s_in", &["put"], &["ingress"], &[&m2s]),
        rule("m2s_out", &["put"], &["egress"], &[&m2s]),
        rule("s2m_in", &["put"], &["ingress"], &[&s2m]),
        rule("s2m_out", &["put"], &["egress"], &[&s2m]),
        rule("estop_in", &["put"], &["ingress"], &[&estop]),
        rule("estop_out", &["put"], &["egress"], &[&estop]),
        rule(
            "subscribe",
            &["declare_subscriber"],
            &["ingress", "egress"],
            &[&m2s, &s2m, &estop],
        ),
        rule(
            "presence",
            &[
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            &["ingress", "egress"],
            &[&alive],
        ),
    ];
    let subjects: Vec<_> = ROLES
        .iter()
        .map(|r| serde_json::json!({"id": r, "cert_common_names": [common_name(&link.pair, r)]}))
        .collect();
    let policy =
        |id: &str, rules: &[&str]| serde_json::json!({"id": id, "rules": rules, "subjects": [id]});
    let policies = vec![
        policy(
            "master",
            &["m2s_in", "s2m_out", "estop_in", "subscribe", "presence"],
        ),
        policy(
            "slave",
            &["s2m_in", "m2s_out", "estop_out", "subscribe", "presence"],
        ),
        policy("observer", &["m2s_out", "s2m_out", "subscribe", "presence"]),
        policy(
            "router",
            &[
                "m2s_in",
                "m2s_out",
                "s2m_in",
                "s2m_out",
                "estop_in",
                "estop_out",
                "subscribe",
                "presence",
            ],
        ),
    ];
    serde_json::json!({"enabled": true, "default_permission": "deny",
        "rules": rules, "subjects": subjects, "policies": policies})
    .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pair_folder_holds_a_ca_and_one_certificate_per_role() {
        let dir = tempfile::tempdir().unwrap();
        let certs = generate("lab", &["localhost".into(), "127.0.0.1".into()], 30).unwrap();
        let written = write(dir.path(), &certs, false).unwrap();
        assert_eq!(written.len(), 9);
        for role in ROLES {
            let (ca, cert, key) = files(dir.path(), role);
            assert!(std::fs::read_to_string(ca)
                .unwrap()
                .contains("BEGIN CERTIFICATE"));
            assert!(std::fs::read_to_string(cert)
                .unwrap()
                .contains("BEGIN CERTIFICATE"));
            let mode = {
                use std::os::unix::fs::PermissionsExt;
                std::fs::metadata(&key).unwrap().permissions().mode() & 0o777
            };
            assert_eq!(mode, 0o600, "{} is readable by others", key.display());
        }
        let e = write(dir.path(), &certs, false).unwrap_err();
        assert!(e.message.contains("exists") && e.code == 2, "{}", e.message);
        assert!(write(dir.path(), &certs, true).is_ok());
        // A target that cannot be replaced fails `--force` before any file is: the folder
        // keeps the pair it had, not halves of two.
        let before: Vec<String> = written
            .iter()
            .filter(|p| !p.ends_with("router-key.pem"))
            .map(|p| std::fs::read_to_string(p).unwrap())
            .collect();
        let key = dir.path().join("router-key.pem");
        std::fs::remove_file(&key).unwrap();
        std::fs::create_dir_all(key.join("x")).unwrap();
        let other = generate("lab", &["localhost".into()], 30).unwrap();
        let e = write(dir.path(), &other, true).unwrap_err();
        assert!(
            e.message.contains("router-key.pem") && e.code == 2,
            "{}",
            e.message
        );
        let after: Vec<String> = written
            .iter()
            .filter(|p| !p.ends_with("router-key.pem"))
            .map(|p| std::fs::read_to_string(p).unwrap())
            .collect();
        assert_eq!(before, after);
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            9,
            "a temporary file left"
        );
    }

    #[test]
    fn settings_name_a_missing_file_and_the_rules_deny_by_default() {
        let link = LinkParams::default();
        let sec = SecurityParams {
            dir: "/nonexistent".into(),
            ..SecurityParams::default()
        };
        let e = zenoh_settings(&sec, &link, "slave").unwrap_err();
        assert!(
            e.contains("/nonexistent/ca.pem") && e.contains("teleop certs"),
            "{e}"
        );
        // Another pair's folder, and a file that is not what its name says, are named.
        let dir = tempfile::tempdir().unwrap();
        write(
            dir.path(),
            &generate("p1", &["localhost".into()], 30).unwrap(),
            false,
        )
        .unwrap();
        let sec = SecurityParams {
            dir: dir.path().display().to_string(),
            ..SecurityParams::default()
        };
        let p1 = LinkParams {
            pair: "p1".into(),
            ..LinkParams::default()
        };
        let other = LinkParams {
            pair: "other".into(),
            ..LinkParams::default()
        };
        assert!(zenoh_settings(&sec, &p1, "slave").is_ok());
        let e = zenoh_settings(&sec, &other, "slave").unwrap_err();
        assert!(
            e.contains("slave-cert.pem")
                && e.contains("teleop-p1-slave, not of teleop-other-slave")
                && e.contains("teleop certs --pair other"),
            "{e}"
        );
        let no_acl = SecurityParams {
            access_control: false,
            ..sec.clone()
        };
        assert!(
            zenoh_settings(&no_acl, &other, "slave").is_ok(),
            "no rules: any name"
        );
        let (_, cert, key) = files(dir.path(), "master");
        std::fs::copy(&cert, &key).unwrap();
        let e = zenoh_settings(&sec, &p1, "master").unwrap_err();
        assert!(
            e.contains("master-key.pem") && e.contains("PRIVATE KEY"),
            "{e}"
        );
        std::fs::write(&cert, "garbage").unwrap();
        let e = zenoh_settings(&sec, &p1, "master").unwrap_err();
        assert!(
            e.contains("master-cert.pem") && e.contains("CERTIFICATE"),
            "{e}"
        );

        let acl: serde_json::Value = serde_json::from_str(&access_control(&link)).unwrap();
        assert_eq!(acl["default_permission"], "deny");
        let observer = &acl["policies"][2];
        assert_eq!(observer["id"], "observer");
        let rules = observer["rules"].as_array().unwrap();
        assert!(rules
            .iter()
            .all(|r| r.as_str().unwrap().ends_with("_out") || r == "subscribe" || r == "presence"));
    }
}
