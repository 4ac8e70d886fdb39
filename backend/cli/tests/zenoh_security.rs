//! Securing a real robot's zenoh link with zenoh's own access control, configured with
//! `--zenoh-config` (docs/reliability.md): the robot accepts only peers with a user name and
//! password from its dictionary, and its ACL lets only operators publish `cmd_vel`. A peer without
//! credentials, and a viewer with them, cannot drive it; an operator can. Over TLS with client
//! certificates (mTLS), only a peer holding a certificate of the robot's CA reaches it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mnav_robot::config::ZenohOptions;
use mnav_robot::link::{LinkOptions, RobotLink, ZenohRobotLink};

const EXE: &str = env!("CARGO_BIN_EXE_mast3r-nav");

/// The robot's side: listen on `endpoint`, accept the users of `dictionary`, and deny `cmd_vel`
/// puts from viewers.
fn robot_config(endpoint: &str, dictionary: &std::path::Path) -> String {
    format!(
        r#"{{
  mode: "peer",
  listen: {{ endpoints: ["{endpoint}"] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{ auth: {{ usrpwd: {{ user: "robot", password: "robot-secret", dictionary_file: "{}" }} }} }},
  access_control: {{
    enabled: true,
    default_permission: "allow",
    rules: [
      {{ id: "no-driving", messages: ["put", "delete"], flows: ["ingress"], permission: "deny",
        key_exprs: ["cmd_vel", "**/cmd_vel"] }},
    ],
    subjects: [{{ id: "viewers", usernames: ["viewer"] }}],
    policies: [{{ rules: ["no-driving"], subjects: ["viewers"] }}],
  }},
}}"#,
        dictionary.display()
    )
}

/// A peer connecting to `endpoint` as `user` (none: no credentials at all).
fn peer_config(endpoint: &str, user: Option<(&str, &str)>) -> String {
    let auth = match user {
        Some((user, password)) => {
            format!(r#"transport: {{ auth: {{ usrpwd: {{ user: "{user}", password: "{password}" }} }} }},"#)
        }
        None => String::new(),
    };
    format!(
        r#"{{
  mode: "peer",
  connect: {{ endpoints: ["{endpoint}"] }},
  listen: {{ endpoints: ["tcp/127.0.0.1:0"] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  {auth}
}}"#
    )
}

fn write(dir: &std::path::Path, name: &str, text: &str) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// `robot drive` forward for a second with the peer config `config`.
fn drive(config: &std::path::Path) {
    let status = Command::new(EXE)
        .args([
            "robot", "drive", "--linear", "0.5", "--for", "1s", "--rate", "50", "--wait", "2s",
        ])
        .arg("--zenoh-config")
        .arg(config)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
}

/// The robot's odometry position as `link` (a viewer's) receives it.
fn position(link: &ZenohRobotLink) -> [f64; 2] {
    let start = Instant::now();
    loop {
        if let Some(o) = link.odometry() {
            let p = o.pose();
            return [p.translation.x, p.translation.y];
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "no odometry reaches the viewer"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn moved(from: [f64; 2], to: [f64; 2]) -> f64 {
    (from[0] - to[0]).hypot(from[1] - to[1])
}

#[test]
fn only_a_peer_with_operator_credentials_drives_the_robot() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", common::free_port());
    let dictionary = write(
        dir.path(),
        "users.txt",
        "operator:drive-secret\nviewer:watch-secret\nrobot:robot-secret\n",
    );
    let robot = write(dir.path(), "robot.json5", &robot_config(&endpoint, &dictionary));
    let _sim = common::sim_robot_with(&["--zenoh-config", robot.to_str().unwrap()]);
    // The test watches odometry as a viewer.
    let viewer = write(
        dir.path(),
        "viewer.json5",
        &peer_config(&endpoint, Some(("viewer", "watch-secret"))),
    );
    let (session, _) = mnav_robot::open_session(&ZenohOptions {
        config_file: Some(viewer.clone()),
        ..ZenohOptions::default()
    })
    .unwrap();
    let link = ZenohRobotLink::open(&session, LinkOptions::default()).unwrap();
    let start = position(&link);

    let stranger = write(dir.path(), "stranger.json5", &peer_config(&endpoint, None));
    drive(&stranger);
    let wrong = write(
        dir.path(),
        "wrong.json5",
        &peer_config(&endpoint, Some(("operator", "guess"))),
    );
    drive(&wrong);
    drive(&viewer);
    std::thread::sleep(Duration::from_millis(500));
    let after = position(&link);
    assert!(
        moved(start, after) < 1e-3,
        "a peer without operator rights moved the robot {:.3} m",
        moved(start, after)
    );

    let operator = write(
        dir.path(),
        "operator.json5",
        &peer_config(&endpoint, Some(("operator", "drive-secret"))),
    );
    drive(&operator);
    std::thread::sleep(Duration::from_millis(500));
    let driven = moved(after, position(&link));
    assert!(driven > 0.2, "the operator drove only {driven:.3} m");
}

/// Runs openssl (the certificates of the TLS test).
fn openssl(dir: &std::path::Path, args: &[&str]) {
    let out = Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .expect("openssl makes the test certificates");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A CA (`<ca>.pem`, `<ca>.key`) in `dir`.
fn make_ca(dir: &std::path::Path, ca: &str) {
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            &format!("{ca}.key"),
            "-out",
            &format!("{ca}.pem"),
            "-days",
            "2",
            "-subj",
            &format!("/CN={ca}"),
            "-addext",
            "basicConstraints=critical,CA:TRUE",
            "-addext",
            "keyUsage=critical,keyCertSign,cRLSign",
        ],
    );
}

/// A certificate for `localhost` named `name`, signed by `ca`.
fn make_cert(dir: &std::path::Path, ca: &str, name: &str) {
    openssl(
        dir,
        &[
            "req",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            &format!("{name}.key"),
            "-out",
            &format!("{name}.csr"),
            "-subj",
            &format!("/CN={name}"),
        ],
    );
    std::fs::write(
        dir.join(format!("{name}.ext")),
        "subjectAltName=DNS:localhost\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n",
    )
    .unwrap();
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            &format!("{name}.csr"),
            "-CA",
            &format!("{ca}.pem"),
            "-CAkey",
            &format!("{ca}.key"),
            "-CAcreateserial",
            "-out",
            &format!("{name}.pem"),
            "-days",
            "2",
            "-extfile",
            &format!("{name}.ext"),
        ],
    );
}

fn tls_config(
    dir: &std::path::Path,
    listen: Option<&str>,
    connect: Option<&str>,
    ca: &str,
    cert: Option<&str>,
) -> String {
    let path = |f: String| dir.join(f).display().to_string();
    let keys = match cert {
        Some(c) => format!(
            r#"listen_private_key: "{k}", listen_certificate: "{p}", connect_private_key: "{k}", connect_certificate: "{p}","#,
            k = path(format!("{c}.key")),
            p = path(format!("{c}.pem"))
        ),
        None => String::new(),
    };
    let list = |e: Option<&str>| e.map(|e| format!(r#""{e}""#)).unwrap_or_default();
    format!(
        r#"{{
  mode: "peer",
  listen: {{ endpoints: [{listen}] }},
  connect: {{ endpoints: [{connect}] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{ link: {{ tls: {{ root_ca_certificate: "{ca}", enable_mtls: true, {keys} }} }} }},
}}"#,
        listen = list(listen),
        connect = list(connect),
        ca = path(format!("{ca}.pem")),
    )
}

#[test]
fn over_mutual_tls_only_a_peer_with_a_certificate_of_the_robots_ca_drives_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    make_ca(d, "fleet-ca");
    make_cert(d, "fleet-ca", "robot");
    make_cert(d, "fleet-ca", "operator");
    make_ca(d, "other-ca");
    make_cert(d, "other-ca", "stranger");
    let endpoint = format!("tls/localhost:{}", common::free_port());
    let robot = write(
        d,
        "robot.json5",
        &tls_config(d, Some(&endpoint), None, "fleet-ca", Some("robot")),
    );
    let _sim = common::sim_robot_with(&["--zenoh-config", robot.to_str().unwrap()]);
    let operator = write(
        d,
        "operator.json5",
        &tls_config(d, None, Some(&endpoint), "fleet-ca", Some("operator")),
    );
    let (session, _) = mnav_robot::open_session(&ZenohOptions {
        config_file: Some(operator.clone()),
        ..ZenohOptions::default()
    })
    .unwrap();
    let link = ZenohRobotLink::open(&session, LinkOptions::default()).unwrap();
    let start = position(&link);
    // Another CA's certificate, and no certificate at all.
    let stranger = write(
        d,
        "stranger.json5",
        &tls_config(d, None, Some(&endpoint), "fleet-ca", Some("stranger")),
    );
    drive(&stranger);
    let anonymous = write(
        d,
        "anonymous.json5",
        &tls_config(d, None, Some(&endpoint), "fleet-ca", None),
    );
    drive(&anonymous);
    std::thread::sleep(Duration::from_millis(500));
    let after = position(&link);
    assert!(
        moved(start, after) < 1e-3,
        "a peer without the fleet's certificate moved the robot"
    );
    drive(&operator);
    std::thread::sleep(Duration::from_millis(500));
    let driven = moved(after, position(&link));
    assert!(driven > 0.2, "the operator drove only {driven:.3} m over TLS");
}
