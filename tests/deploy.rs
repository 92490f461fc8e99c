//! The Kubernetes manifests of `deploy/kubernetes/`, validated offline
//! against the schemas of a current Kubernetes release (those that
//! `kubernetes-validate` ships, strict: unknown fields refused), since no
//! cluster runs here. Every resource must pass except the cert-manager
//! `Certificate` of `tls.yaml`, a custom resource with no schema there.
//! And the check bites: a copy with one wrong type is refused. The tool
//! lives in `.venv-clients` (`scripts/install-python-clients.sh`);
//! without it this is skipped with a message, except under `CI=true`.

use std::path::PathBuf;
use std::process::{Command, Output};

use crate::util::{root, tmp, under_ci};

/// Custom resources the schemas cannot know: (file, kind).
const CUSTOM: [(&str, &str); 1] = [("tls.yaml", "Certificate")];

fn validator() -> Option<PathBuf> {
    let bin = root().join(".venv-clients/bin/kubernetes-validate");
    if Command::new(&bin).arg("--version").output().is_ok_and(|o| o.status.success()) {
        return Some(bin);
    }
    assert!(!under_ci(), "{} is missing under CI=true: run scripts/install-python-clients.sh", bin.display());
    eprintln!("SKIPPED: no kubernetes-validate (run scripts/install-python-clients.sh)");
    None
}

fn validate(bin: &PathBuf, files: &[PathBuf]) -> Output {
    Command::new(bin).arg("--strict").args(files).output().unwrap()
}

fn manifests() -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(root().join("deploy/kubernetes"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "yaml"))
        .collect();
    files.sort();
    files
}

#[test]
fn the_kubernetes_manifests_validate_against_a_current_release_and_a_wrong_type_is_refused() {
    let Some(bin) = validator() else { return };
    let files = manifests();
    assert!(files.len() >= 4, "{files:?}");
    let o = validate(&bin, &files);
    let out = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{out}");
    // Every document of every file was checked: passed, or one of ours
    // the schemas cannot know.
    for f in &files {
        let name = f.file_name().unwrap().to_string_lossy();
        let text = std::fs::read_to_string(f).unwrap();
        let documents = text.split("\n---").filter(|d| d.contains("kind:")).count();
        let passed = out.lines().filter(|l| l.contains(&*name) && l.contains(" passed for resource ")).count();
        let custom =
            CUSTOM.iter().filter(|(file, kind)| *file == name && text.contains(&format!("kind: {kind}"))).count();
        assert_eq!(passed + custom, documents, "{name}: {passed} passed of {documents}:\n{out}");
    }

    // The workers' Deployment with a string for its replica count, and a
    // field Kubernetes does not have: both refused, naming them.
    let dir = tmp("deploy");
    let workers = std::fs::read_to_string(root().join("deploy/kubernetes/workers.yaml")).unwrap();
    let (from, to) = ("replicas:", "replicas: \"two\" #");
    assert!(workers.contains(from), "{workers}");
    let broken = dir.path().join("workers.yaml");
    std::fs::write(&broken, workers.replacen(from, to, 1)).unwrap();
    let o = validate(&bin, std::slice::from_ref(&broken));
    assert!(!o.status.success(), "a string replica count passed");
    assert!(String::from_utf8_lossy(&o.stdout).contains("spec.replicas"), "{}", String::from_utf8_lossy(&o.stdout));
    std::fs::write(&broken, workers.replacen("replicas:", "replicaz: 2\n  replicas:", 1)).unwrap();
    let o = validate(&bin, &[broken]);
    assert!(!o.status.success(), "an unknown field passed under --strict: {}", String::from_utf8_lossy(&o.stdout));
}
