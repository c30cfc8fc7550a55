//! Sending a scan's results to a real PACS (issue 23): Orthanc (the Debian package `orthanc`,
//! which `scripts/test` installs) started by the test on free loopback ports with its own storage,
//! and queried back through its REST API.
//!
//! One scan of the right-thoracic 25° phantom (`spinesweep serve`, `--speed max`):
//! 1. the PACS is not there yet: the scan completes all the same, and its send stays `queued`
//!    with the connection's error and a growing attempt count while requests are answered;
//! 2. the server is killed and Orthanc started on the configured port; the restarted server sends
//!    what was queued (the queue is in the database): `sent`, one attempt after the restart;
//! 3. Orthanc holds the coronal image, the annotated image and the structured report in one
//!    study: the PatientID is the record's, the StudyInstanceUID the one of `coronal.dcm`, and the
//!    report (read back with pydicom from the file Orthanc stored) carries the results' angles in
//!    UCUM degrees;
//! 4. a resend stores the same three instances again (no duplicates).
//!
//! Without Orthanc or a Python with pydicom the test fails, it is not skipped.
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[path = "support/server.rs"]
mod support;
use support::*;

const PACS_AET: &str = "SPSW-TEST-PACS";

struct Orthanc {
    child: Child,
    http: String,
}

impl Drop for Orthanc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn orthanc_binary() -> PathBuf {
    let candidates = [
        std::env::var_os("SPINESWEEP_ORTHANC").map(PathBuf::from),
        Some(PathBuf::from("/usr/sbin/Orthanc")),
        Some(PathBuf::from("/usr/bin/Orthanc")),
    ];
    candidates
        .into_iter()
        .flatten()
        .find(|p| p.is_file())
        .expect("no Orthanc (SPINESWEEP_ORTHANC, /usr/sbin/Orthanc): run scripts/test, which installs the Debian package orthanc")
}

fn python_with_pydicom() -> PathBuf {
    let python = match std::env::var_os("SPINESWEEP_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => Path::new(ROOT).join("target/pyenv/bin/python"),
    };
    let ok = Command::new(&python)
        .args(["-c", "import pydicom"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "no Python with pydicom at {}: run scripts/test",
        python.display()
    );
    python
}

/// A port nothing listens on right now (the kernel's pick, released).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// Orthanc with its storage under `dir`, DICOM on `dicom_port`, REST on `http_port` (loopback
/// only: remote access off), no plugins.
fn start_orthanc(dir: &Path, dicom_port: u16, http_port: u16) -> Orthanc {
    let config = json!({
        "Name": "spinesweep-test",
        "StorageDirectory": dir.join("storage"),
        "IndexDirectory": dir.join("index"),
        "Plugins": [],
        "HttpServerEnabled": true,
        "HttpPort": http_port,
        "RemoteAccessAllowed": false,
        "AuthenticationEnabled": false,
        "OrthancExplorerEnabled": false,
        "WebDavEnabled": false,
        "DicomServerEnabled": true,
        "DicomPort": dicom_port,
        "DicomAet": PACS_AET,
        "DicomCheckCalledAet": true,
        "DicomAlwaysAllowStore": true,
        "DicomScpTimeout": 10,
        "UnknownSopClassAccepted": false,
        "SaveJobs": false,
        "HttpThreadsCount": 4,
        "DicomThreadsCount": 2,
    });
    let path = dir.join("orthanc.json");
    std::fs::write(&path, config.to_string()).expect("orthanc config");
    let log = std::fs::File::create(dir.join("orthanc.log")).expect("log");
    let child = Command::new(orthanc_binary())
        .arg(&path)
        .stdin(Stdio::null())
        .stdout(log.try_clone().expect("log"))
        .stderr(log)
        .spawn()
        .expect("starting Orthanc");
    let orthanc = Orthanc {
        child,
        http: format!("127.0.0.1:{http_port}"),
    };
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if std::net::TcpStream::connect(&orthanc.http).is_ok() {
            break orthanc;
        }
        assert!(
            Instant::now() < deadline,
            "Orthanc did not listen within 60 s: {}",
            std::fs::read_to_string(dir.join("orthanc.log")).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

async fn orthanc_json(o: &Orthanc, method: &str, path: &str, body: Option<Value>) -> Value {
    let (s, v) = json_call(&o.http, method, path, None, body).await;
    assert_eq!(s, 200, "Orthanc {method} {path}: {v}");
    v
}

async fn scan_status(addr: &str, cookie: &str, id: i64) -> Value {
    let (s, scan) = json_call(
        addr,
        "GET",
        &format!("/api/v1/scans/{id}"),
        Some(cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{scan}");
    scan
}

/// Polls the scan until `done` holds for it.
async fn wait_scan(
    addr: &str,
    cookie: &str,
    id: i64,
    what: &str,
    done: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + Duration::from_secs(600);
    loop {
        let scan = scan_status(addr, cookie, id).await;
        if done(&scan) {
            return scan;
        }
        assert!(
            Instant::now() < deadline,
            "{what}: not within 600 s: {scan}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

fn with_pacs(config: &Path, port: u16) {
    let mut text = std::fs::read_to_string(config).expect("config");
    text.push_str(&format!(
        "[pacs]\nhost = \"127.0.0.1\"\nport = {port}\ncalled_ae_title = \"{PACS_AET}\"\n\
         calling_ae_title = \"SPINESWEEP-CI\"\ntimeout_s = 5.0\nretry_initial_s = 0.5\n\
         retry_max_s = 2.0\nmax_attempts = 1000\n"
    ));
    std::fs::write(config, text).expect("config");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_reach_orthanc_by_c_store_after_the_pacs_comes_back_and_a_restart() {
    let python = python_with_pydicom();
    let _ = orthanc_binary();
    let dir = tempdir("pacs-orthanc");
    let config = write_config_with(&dir, "max", "right-thoracic-25.toml");
    let (dicom_port, http_port) = (free_port(), free_port());
    with_pacs(&config, dicom_port);

    // 1. No PACS yet.
    let server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let id = new_scan_of(&addr, &cookie, None).await;
    let before = scan_status(&addr, &cookie, id).await;
    assert_eq!(before["pacs"], Value::Null, "nothing to send yet: {before}");
    let (s, r) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{r}");
    let queued = wait_scan(&addr, &cookie, id, "a failed attempt", |s| {
        s["pacs"]["attempts"].as_i64().unwrap_or(0) >= 2
    })
    .await;
    assert_eq!(
        queued["state"], "completed",
        "the scan is not held up: {queued}"
    );
    assert_eq!(queued["pacs"]["state"], "queued", "{queued}");
    let err = queued["pacs"]["last_error"].as_str().expect("last_error");
    assert!(err.contains("association"), "{err}");
    let (s, results) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/results"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{results}");
    let (s, _, coronal) = http(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/coronal.dcm"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200);
    drop(server);

    // 2. Orthanc comes up on the configured port; the restarted server sends the queued results.
    let orthanc = start_orthanc(&dir, dicom_port, http_port);
    let server = start(&config);
    let addr = server.addr.clone();
    let (s, headers, _) = http(
        &addr,
        "POST",
        "/api/v1/session",
        None,
        Some(json!({"name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(s, 200, "login after the restart");
    let cookie = headers
        .iter()
        .find(|(k, _)| k == "set-cookie")
        .expect("cookie")
        .1
        .split(';')
        .next()
        .expect("cookie")
        .to_string();
    let sent = wait_scan(&addr, &cookie, id, "the send after the restart", |s| {
        s["pacs"]["state"] == "sent"
    })
    .await;
    assert_eq!(sent["pacs"]["last_error"], Value::Null, "{sent}");

    // 3. What Orthanc holds.
    let coronal = dicom_object::from_reader(&coronal[128..])
        .expect("coronal.dcm")
        .into_inner();
    let tag = |t| {
        coronal
            .element(t)
            .expect("tag")
            .to_str()
            .expect("text")
            .trim_end_matches('\0')
            .to_string()
    };
    let study_uid = tag(dicom_dictionary_std::tags::STUDY_INSTANCE_UID);
    let patient_id = tag(dicom_dictionary_std::tags::PATIENT_ID);
    assert_eq!(patient_id, "E2E-1");
    let found = orthanc_json(
        &orthanc,
        "POST",
        "/tools/find",
        Some(json!({
        "Level": "Instance", "Query": {"StudyInstanceUID": study_uid}, "Expand": true})),
    )
    .await;
    let instances = found.as_array().expect("instances");
    assert_eq!(instances.len(), 3, "coronal, annotated, report: {found}");
    let mut by_modality = std::collections::BTreeMap::new();
    for inst in instances {
        let oid = inst["ID"].as_str().expect("id");
        let tags = orthanc_json(
            &orthanc,
            "GET",
            &format!("/instances/{oid}/simplified-tags"),
            None,
        )
        .await;
        assert_eq!(tags["PatientID"], patient_id.as_str(), "{tags}");
        assert_eq!(tags["StudyInstanceUID"], study_uid.as_str(), "{tags}");
        by_modality
            .entry(tags["Modality"].as_str().expect("modality").to_string())
            .or_insert_with(Vec::new)
            .push((oid.to_string(), tags));
    }
    let images = &by_modality["US"];
    assert_eq!(images.len(), 2, "{by_modality:?}");
    let mut kinds: Vec<&str> = images
        .iter()
        .map(|(_, t)| t["PhotometricInterpretation"].as_str().expect("pi"))
        .collect();
    kinds.sort_unstable();
    assert_eq!(kinds, ["MONOCHROME2", "RGB"]);
    let (sr_id, sr_tags) = &by_modality["SR"][0];
    assert_eq!(sr_tags["SOPClassUID"], "1.2.840.10008.5.1.4.1.1.88.33");
    let (s, _, sr_file) = http(
        &orthanc.http,
        "GET",
        &format!("/instances/{sr_id}/file"),
        None,
        None,
    )
    .await;
    assert_eq!(s, 200);
    let sr_path = dir.join("report.dcm");
    std::fs::write(&sr_path, &sr_file).expect("sr");
    let out = Command::new(&python)
        .arg(Path::new(ROOT).join("tests/python/read_sr.py"))
        .arg(&sr_path)
        .output()
        .expect("python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let sr: Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(sr["patient_id"], patient_id.as_str());
    assert_eq!(sr["study_instance_uid"], study_uid.as_str());
    let curves = results["curves"].as_array().expect("curves");
    assert!(!curves.is_empty(), "the phantom has a curve: {results}");
    let groups = sr["groups"].as_array().expect("groups");
    assert_eq!(groups.len(), curves.len(), "{sr}");
    for (curve, group) in curves.iter().zip(groups) {
        let items = group.as_array().expect("items");
        let num = |code: &str| {
            items
                .iter()
                .find(|i| i["concept"]["value"] == code)
                .cloned()
        };
        let cobb = num("COBB-ANGLE").expect("a Cobb angle");
        let angle = curve["angle_deg"].as_f64().expect("angle");
        assert!(
            (cobb["value"].as_f64().expect("value") - angle).abs() < 0.006,
            "{cobb} vs {curve}"
        );
        assert_eq!(
            cobb["units"],
            json!({"value": "deg", "scheme": "UCUM", "meaning": "degree"})
        );
        if let Some(spinous) = curve["spinous_angle_deg"].as_f64() {
            let item = num("SPINOUS-ANGLE").expect("a spinous angle");
            assert!(
                (item["value"].as_f64().expect("value") - spinous).abs() < 0.006,
                "{item}"
            );
        }
        let apex = num("APEX").expect("apex");
        assert_eq!(apex["text"], curve["apex"]);
        let side = num("272741003").expect("laterality");
        let meaning = side["code"]["meaning"]
            .as_str()
            .expect("meaning")
            .to_lowercase();
        assert_eq!(meaning, curve["side"].as_str().expect("side"));
    }

    // 4. A resend stores the same instances again.
    let (s, r) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/pacs/resend"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 202, "{r}");
    let again = wait_scan(&addr, &cookie, id, "the resend", |s| {
        s["pacs"]["state"] == "sent" && s["pacs"]["attempts"] == 1
    })
    .await;
    assert_eq!(again["pacs"]["last_error"], Value::Null);
    let found = orthanc_json(
        &orthanc,
        "POST",
        "/tools/find",
        Some(json!({
        "Level": "Instance", "Query": {"StudyInstanceUID": study_uid}})),
    )
    .await;
    assert_eq!(found.as_array().expect("ids").len(), 3, "{found}");
    let (s, audit) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/audit?target_kind=scan&target_id={id}"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{audit}");
    let actions: Vec<&str> = audit["items"]
        .as_array()
        .map(|a| a.iter().filter_map(|e| e["action"].as_str()).collect())
        .unwrap_or_default();
    assert!(
        actions.contains(&"pacs_send") && actions.contains(&"pacs_resend"),
        "{audit}"
    );
}
