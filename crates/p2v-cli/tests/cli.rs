//! The `p2v` binary end to end: bad input fails cleanly, output is deterministic, the bundled
//! roundtrip works.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn p2v(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_p2v")).args(args).output().expect("run p2v")
}

fn meshes() -> PathBuf {
    if let Some(dir) = std::env::var_os("P2V_MESHES") {
        return PathBuf::from(dir);
    }
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    here.ancestors().map(|a| a.join("shared/meshes")).find(|p| p.is_dir()).expect("shared/meshes")
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// A failure: non-zero exit, one `error:` line on stderr, no panic, and no output file.
fn assert_clean_failure(out: &Output, output_file: &Path, what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{what}: succeeded");
    assert!(!stderr.contains("panicked"), "{what}: panicked: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{what}: expected one error line, got {stderr:?}");
    assert!(lines[0].starts_with("error: "), "{what}: {stderr:?}");
    assert!(!output_file.exists(), "{what}: left {}", output_file.display());
}

#[test]
fn truncated_and_garbage_meshes_fail_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("out.p2v");
    let garbage: Vec<u8> =
        (0..4000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    for name in ["spot.obj", "Duck.glb", "ADIS16480.STL", "igea.ply", "bunny.ply", "cycloidal.ply"]
    {
        let bytes = std::fs::read(meshes().join(name)).expect("read mesh");
        let ext = Path::new(name).extension().and_then(|e| e.to_str()).expect("extension");
        for (kind, data) in [
            ("truncated", &bytes[..bytes.len() / 3]),
            ("garbage", &garbage[..]),
            ("empty", &[][..]),
        ] {
            let input = dir.path().join(format!("{kind}.{ext}"));
            std::fs::write(&input, data).expect("write input");
            let res = p2v(&["encode", s(&input), "-o", s(&out), "--res", "32", "--quiet"]);
            assert_clean_failure(&res, &out, &format!("{kind} {name}"));
        }
    }
}

#[test]
fn bad_token_files_and_options_fail_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let tokens = dir.path().join("spot.p2v");
    let spot = meshes().join("spot.obj");
    let ok = p2v(&["encode", s(&spot), "-o", s(&tokens), "--res", "32", "--quiet"]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let bytes = std::fs::read(&tokens).expect("tokens");

    let mesh_out = dir.path().join("out.obj");
    let truncated = dir.path().join("truncated.p2v");
    std::fs::write(&truncated, &bytes[..bytes.len() - 10]).expect("write");
    assert_clean_failure(
        &p2v(&["decode", s(&truncated), "-o", s(&mesh_out)]),
        &mesh_out,
        "truncated p2v",
    );

    let needle = br#"\"version\":1"#;
    let at = bytes
        .windows(needle.len())
        .position(|w| w == needle)
        .expect("the header holds the version");
    let mut v2 = bytes.clone();
    v2[at + needle.len() - 1] = b'2';
    let other = dir.path().join("v2.p2v");
    std::fs::write(&other, &v2).expect("write");
    let res = p2v(&["decode", s(&other), "-o", s(&mesh_out)]);
    assert_clean_failure(&res, &mesh_out, "version 2");
    assert!(String::from_utf8_lossy(&res.stderr).contains("version 2"));

    let p2v_out = dir.path().join("r.p2v");
    for res in ["0", "100000", "-3", "abc"] {
        let out = p2v(&["encode", s(&spot), "-o", s(&p2v_out), "--res", res]);
        assert!(!out.status.success(), "--res {res} succeeded");
        assert!(!p2v_out.exists());
    }
    let out = p2v(&["encode", s(&spot), "-o", s(&p2v_out), "--preset", "pivot-100000"]);
    assert_clean_failure(&out, &p2v_out, "pivot-100000");
    let out = p2v(&["decode", s(&tokens), "-o", s(&dir.path().join("x.xyz"))]);
    assert_clean_failure(&out, &dir.path().join("x.xyz"), "unknown output extension");
}

#[test]
fn encoding_is_byte_identical_across_runs_and_thread_counts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let input = meshes().join("fandisk.obj");
    let mut files = Vec::new();
    for threads in ["1", "2", "2"] {
        let out = dir.path().join(format!("t{threads}-{}.p2v", files.len()));
        let res = p2v(&[
            "encode",
            s(&input),
            "-o",
            s(&out),
            "--res",
            "128",
            "--threads",
            threads,
            "--quiet",
        ]);
        assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
        files.push(std::fs::read(&out).expect("read tokens"));
    }
    assert_eq!(files[0], files[1]);
    assert_eq!(files[1], files[2]);
}

#[test]
fn bundled_roundtrip_and_info_work() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("spot.glb");
    let res = p2v(&["roundtrip", "-o", s(&out), "--res", "128", "--json"]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let report: serde_json::Value = serde_json::from_slice(&res.stdout).expect("json report");
    assert_eq!(report["decoded_mesh"]["watertight"], true, "{report}");
    assert!(report["tokens"].as_u64().is_some_and(|n| n > 10_000));
    assert!(out.exists());

    let tokens = dir.path().join("spot.p2v");
    let spot = meshes().join("spot.obj");
    assert!(
        p2v(&["encode", s(&spot), "-o", s(&tokens), "--res", "64", "--quiet"]).status.success()
    );
    let info: serde_json::Value =
        serde_json::from_slice(&p2v(&["info", s(&tokens), "--json"]).stdout).expect("token info");
    assert_eq!(info["metadata"]["preset"], "pivot-64");
    let info: serde_json::Value =
        serde_json::from_slice(&p2v(&["info", s(&spot), "--json"]).stdout).expect("mesh info");
    assert_eq!(info["cleaned"]["triangles"], 5856);
    assert_eq!(info["cleaned"]["watertight"], true);
}

/// `p2v` with extra environment variables.
fn p2v_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_p2v"));
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.args(args).output().expect("run p2v")
}

#[test]
fn vae_roundtrip_of_a_watertight_mesh_is_decoded_and_scored() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("spot.vae.obj");
    let spot = meshes().join("spot.obj");
    let args = [
        "vae",
        "roundtrip",
        s(&spot),
        "-o",
        s(&out),
        "--preset",
        "pivot-128",
        "--samples",
        "20000",
    ];
    let res = p2v(&[&args[..], &["--json", "--threads", "2"]].concat());
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let report: serde_json::Value = serde_json::from_slice(&res.stdout).expect("json report");
    // The shipped CPU-trained model's tokens leave cracks that crack closing does not close
    // (models/vae-small/README.md), so only the direct decode is required to be closed; the
    // VAE decode's topology is reported.
    assert_eq!(report["direct_mesh"]["watertight"], true, "{report}");
    assert!(report["vae_mesh"]["boundary_edges"].is_u64(), "{report}");
    for key in ["metrics_direct", "metrics_vae"] {
        let f = report[key]["fscore"]["0.002"].as_f64().expect("F-score at 0.002");
        assert!((0.0..=1.0).contains(&f), "{key}: {f}");
    }
    assert!(report["vae_tokens"].as_u64().is_some_and(|n| n > 0), "{report}");
    assert!(out.exists());
}

#[test]
fn vae_encode_and_decode_files_and_fail_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (tokens, latents, back) =
        (dir.path().join("s.p2v"), dir.path().join("s.latents"), dir.path().join("s.vae.p2v"));
    let spot = meshes().join("spot.obj");
    assert!(
        p2v(&["encode", s(&spot), "-o", s(&tokens), "--res", "64", "--quiet"]).status.success()
    );
    let res = p2v(&["vae", "encode", s(&tokens), "-o", s(&latents), "--json"]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let report: serde_json::Value = serde_json::from_slice(&res.stdout).expect("json report");
    assert!(report["blocks"].as_u64().is_some_and(|n| n > 0), "{report}");
    let res = p2v(&["vae", "decode", s(&latents), "-o", s(&back), "--json"]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let info: serde_json::Value =
        serde_json::from_slice(&p2v(&["info", s(&back), "--json"]).stdout).expect("token info");
    assert_eq!(info["metadata"]["preset"], "pivot-64");

    let missing = dir.path().join("missing.latents");
    let res = p2v_env(
        &["vae", "encode", s(&tokens), "-o", s(&missing)],
        &[("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")],
    );
    assert_clean_failure(&res, &missing, "no ONNX Runtime");
    assert!(String::from_utf8_lossy(&res.stderr).contains("pip install onnxruntime"));
    let res = p2v(&["vae", "decode", s(&tokens), "-o", s(&missing)]);
    assert_clean_failure(&res, &missing, "a token file given as latents");
    let res = p2v(&["vae", "encode", s(&tokens), "-o", s(&missing), "--model", s(dir.path())]);
    assert_clean_failure(&res, &missing, "no model");
}
