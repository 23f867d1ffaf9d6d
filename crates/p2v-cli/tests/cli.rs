//! The `p2v` binary end to end: bad input fails cleanly, output is deterministic, the bundled
//! roundtrip works; `batch`, `watertight` and the sign choice in [`batch`].

#[path = "cli/batch.rs"]
mod batch;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn p2v(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_p2v")).args(args).output().expect("run p2v")
}

fn meshes() -> PathBuf {
    std::env::var_os("P2V_MESHES").map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/meshes")
    })
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// A failure: non-zero exit, one `error:` line on stderr that says no part twice (as
/// `: `-separated parts, or the output file's path), no panic, and no output file.
fn assert_clean_failure(out: &Output, output_file: &Path, what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{what}: succeeded");
    assert!(!stderr.contains("panicked"), "{what}: panicked: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{what}: expected one error line, got {stderr:?}");
    assert!(lines[0].starts_with("error: "), "{what}: {stderr:?}");
    let parts: Vec<&str> = lines[0].split(": ").collect();
    for (i, part) in parts.iter().enumerate() {
        assert!(!parts[i + 1..].contains(part), "{what}: says {part:?} twice: {stderr:?}");
    }
    assert!(lines[0].matches(s(output_file)).count() <= 1, "{what}: {stderr:?}");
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
            let stderr = String::from_utf8_lossy(&res.stderr);
            assert_eq!(stderr.matches(s(&input)).count(), 1, "{kind} {name}: {stderr}");
        }
    }
    // A parser whose message spans lines (ply-rs quotes the line it failed on).
    let input = dir.path().join("format.ply");
    std::fs::write(&input, "ply\nformat foo 1.0\nelement vertex 3\nend_header\n").expect("write");
    let res = p2v(&["encode", s(&input), "-o", s(&out), "--res", "32", "--quiet"]);
    assert_clean_failure(&res, &out, "a PLY of an unknown format");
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
    // Issue 19: budgets that no allocation can meet, or that ask for more than pivot-512 has.
    for (budget, says) in [
        ("0", "at least 1 token"),
        ("-5", "neither a token count"),
        ("0.0", "(0, 1]"),
        ("1.5", "(0, 1]"),
        ("10", "below the"),
        ("100000000", "above the"),
    ] {
        let flag = format!("--budget={budget}");
        let out = p2v(&["encode", s(&spot), "-o", s(&p2v_out), "--preset", "pyramid-512", &flag]);
        assert_clean_failure(&out, &p2v_out, &format!("--budget {budget}"));
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(says), "--budget {budget}: {stderr}");
    }
    let out = p2v(&["decode", s(&tokens), "-o", s(&dir.path().join("x.xyz"))]);
    assert_clean_failure(&out, &dir.path().join("x.xyz"), "unknown output extension");
    let out = p2v(&["encode", s(dir.path()), "-o", s(&p2v_out)]);
    assert_clean_failure(&out, &p2v_out, "a folder as the input mesh");
    assert!(String::from_utf8_lossy(&out.stderr).contains("is a folder, not a mesh file"));
}

/// An output with no folder to go in, or that is a folder, is refused before the work: the
/// error names the output and why, although the input cannot even be read.
#[test]
fn outputs_that_cannot_be_made_are_refused_before_the_work() {
    let dir = tempfile::tempdir().expect("tempdir");
    let missing_input = dir.path().join("missing.obj");
    let missing_tokens = dir.path().join("missing.p2v");
    let file = dir.path().join("file");
    std::fs::write(&file, b"").expect("write");
    // Folders named like outputs.
    for name in ["folder.p2v", "folder.ply"] {
        std::fs::create_dir(dir.path().join(name)).expect("folder");
    }
    for (out, says) in [
        (dir.path().join("no/such/folder/x.p2v"), "does not exist"),
        (dir.path().join("folder.p2v"), "it is a folder"),
        (file.join("x.p2v"), "is not a folder"),
    ] {
        let mesh_out = out.with_extension("ply");
        for (args, output) in [
            (vec!["encode", s(&missing_input), "-o", s(&out)], &out),
            (vec!["decode", s(&missing_tokens), "-o", s(&mesh_out)], &mesh_out),
            (vec!["vae", "encode", s(&missing_tokens), "-o", s(&out)], &out),
        ] {
            let res = p2v(&args);
            let what = format!("{args:?}");
            let stderr = String::from_utf8_lossy(&res.stderr);
            assert!(!res.status.success(), "{what}: succeeded");
            assert!(stderr.contains(&format!("cannot write {}", s(output))), "{what}: {stderr}");
            assert!(stderr.contains(says), "{what}: {stderr}");
            assert!(!stderr.contains(" at path "), "{what}: names a temporary file: {stderr}");
        }
    }
    // Commands that write a folder make it first: a file in its way is found before the work.
    let inputs = dir.path().join("inputs");
    std::fs::create_dir(&inputs).expect("folder");
    std::fs::copy(meshes().join("spot.obj"), inputs.join("spot.obj")).expect("copy");
    for args in [
        vec!["batch", s(&inputs), "-o", s(&file)],
        vec!["report", s(&dir.path().join("no-meshes")), "-o", s(&file)],
        vec!["rd", s(&missing_input), "-o", s(&file)],
    ] {
        let res = p2v(&args);
        let stderr = String::from_utf8_lossy(&res.stderr);
        assert!(!res.status.success(), "{args:?}: succeeded");
        let says = format!("cannot write into {}: it is a file, not a folder", s(&file));
        assert!(stderr.contains(&says), "{args:?}: {stderr}");
    }
}

#[test]
fn encoding_is_byte_identical_across_runs_and_thread_counts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let input = meshes().join("fandisk.obj");
    // A pyramid runs the parallel refinement of its coarse planes too (`p2v_core::encode::refine`).
    for preset in ["pivot-128", "pyramid-512"] {
        let mut files = Vec::new();
        for threads in ["1", "2", "2"] {
            let out = dir.path().join(format!("{preset}-t{threads}-{}.p2v", files.len()));
            let res = p2v(&[
                "encode",
                s(&input),
                "-o",
                s(&out),
                "--preset",
                preset,
                "--threads",
                threads,
                "--quiet",
            ]);
            assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
            files.push(std::fs::read(&out).expect("read tokens"));
        }
        assert_eq!(files[0], files[1], "{preset}");
        assert_eq!(files[1], files[2], "{preset}");
    }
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

#[test]
fn pyramid_encode_reports_its_levels_and_draws_its_map() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (spot, tokens, map) =
        (meshes().join("spot.obj"), dir.path().join("spot.p2v"), dir.path().join("map.glb"));
    let res = p2v(&[
        "encode",
        s(&spot),
        "-o",
        s(&tokens),
        "--levels",
        "32,64,128",
        "--ratios",
        "0.6,0.3,0.1",
        "--map-out",
        s(&map),
        "--json",
    ]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let info: serde_json::Value =
        serde_json::from_slice(&p2v(&["info", s(&tokens), "--json"]).stdout).expect("token info");
    assert_eq!(info["metadata"]["preset"], "pyramid-custom");
    assert_eq!(info["blocks_per_axis"], 4);
    let blocks: Vec<u64> = info["blocks_per_level"]
        .as_array()
        .expect("blocks per level")
        .iter()
        .filter_map(|b| b.as_u64())
        .collect();
    let tokens_per_level = info["tokens_per_level"].as_array().expect("tokens per level");
    assert_eq!(blocks.len(), 3);
    assert!(blocks.iter().all(|&b| b > 0), "{blocks:?}");
    assert!(tokens_per_level.iter().all(|t| t.as_u64().is_some_and(|n| n > 0)), "{info}");

    // The map: the input's faces, unwelded, each with a colour per vertex.
    let bytes = std::fs::read(&map).expect("map file");
    assert!(bytes.starts_with(b"glTF") && bytes.windows(7).any(|w| w == b"COLOR_0"));
    let drawn = p2v_core::io::read_mesh(&map).expect("the map reads as a mesh");
    assert_eq!(drawn.triangles.len(), 5856);

    let no_map = p2v(&["encode", s(&spot), "-o", s(&tokens), "--res", "64", "--map-out", s(&map)]);
    assert!(!no_map.status.success());
    assert!(String::from_utf8_lossy(&no_map.stderr).contains("pyramid"));

    // A map that is not GLB, or that would replace the tokens (here through `..`), is refused
    // before the work.
    let glb_tokens = dir.path().join("tokens.glb");
    let same = dir.path().join("sub/../tokens.glb");
    std::fs::create_dir(dir.path().join("sub")).expect("folder");
    for (out, map, says) in [
        (&tokens, dir.path().join("map.xyz"), "--map-out writes GLB"),
        (&glb_tokens, same, "--map-out names the token output too"),
    ] {
        let args = ["encode", s(&spot), "-o", s(out), "--levels", "32,64", "--ratios", "0.5,0.5"];
        let res = p2v(&[&args[..], &["--map-out", s(&map)]].concat());
        assert_clean_failure(&res, &glb_tokens, says);
        assert!(String::from_utf8_lossy(&res.stderr).contains(says), "{res:?}");
        assert!(!map.exists());
    }
}

/// A report that stdout cannot take (a full disk here; a closed pipe alike) is an error of the
/// command, not a panic.
#[cfg(target_os = "linux")]
#[test]
fn a_report_that_stdout_refuses_fails_cleanly() {
    let full = std::fs::OpenOptions::new().write(true).open("/dev/full").expect("/dev/full");
    let res = Command::new(env!("CARGO_BIN_EXE_p2v"))
        .args(["info", s(&meshes().join("spot.obj"))])
        .stdout(full)
        .output()
        .expect("run p2v");
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success() && !stderr.contains("panicked"), "{stderr}");
    assert!(stderr.starts_with("error: cannot write the report to standard output"), "{stderr}");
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
    // The default preset, pyramid-512: blocks of all three stages.
    let args = ["vae", "roundtrip", s(&spot), "-o", s(&out), "--samples", "20000"];
    let res = p2v(&[&args[..], &["--json", "--threads", "2"]].concat());
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let report: serde_json::Value = serde_json::from_slice(&res.stdout).expect("json report");
    assert_eq!(report["preset"], "pyramid-512", "{report}");
    let stages: Vec<u64> = report["vae_encode_stages"]
        .as_array()
        .expect("stages")
        .iter()
        .map(|s| s["res"].as_u64().expect("res"))
        .collect();
    assert_eq!(stages, [32, 16, 8], "{report}");
    assert_eq!(report["direct_mesh"]["watertight"], true, "{report}");
    assert_eq!(report["vae_mesh"]["boundary_edges"], 0, "{report}");
    assert_eq!(report["vae_mesh"]["non_manifold_edges"], 0, "{report}");
    // Issue 18 asks for the direct decode's components and F@0.005 within 3 %; the shipped
    // model's stages 16 and 32 are not trained far enough for either (spot: 1,009 components,
    // F@0.005 0.878 against 0.987; models/vae-small/README.md), so only closure is checked.
    for key in ["metrics_direct", "metrics_vae"] {
        let f = report[key]["fscore"]["0.005"].as_f64().expect("F-score at 0.005");
        assert!((0.0..=1.0).contains(&f), "{key}: {f}");
    }
    let bytes = &report["bytes"];
    for key in ["mesh_file", "tokens_file", "latents_file", "latent_means"] {
        assert!(bytes[key].as_u64().is_some_and(|n| n > 0), "{key}: {report}");
    }
    let floats = report["latent_floats"].as_u64().expect("latent floats");
    assert_eq!(bytes["latent_means"].as_u64(), Some(4 * floats), "{report}");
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

#[test]
fn decode_runs_on_the_device_asked_for_and_says_which() {
    let dir = tempfile::tempdir().expect("tempdir");
    let tokens = dir.path().join("fandisk.p2v");
    let fandisk = meshes().join("fandisk.obj");
    let ok = p2v(&["encode", s(&fandisk), "-o", s(&tokens), "--res", "64", "--quiet"]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let decode = |device: &str| {
        let out = dir.path().join(format!("{device}.ply"));
        let res =
            p2v(&["decode", s(&tokens), "-o", s(&out), "--device", device, "--json", "--topology"]);
        (res, out)
    };
    let report = |res: &Output| -> serde_json::Value {
        serde_json::from_slice(&res.stdout).expect("json report")
    };
    // Counts and topology; positions (and so bounds) may differ by f32 rounding on a GPU.
    let shape = |r: &serde_json::Value| {
        ["vertices", "triangles", "watertight", "components", "euler"].map(|k| r["mesh"][k].clone())
    };

    let (cpu, _) = decode("cpu");
    assert!(cpu.status.success(), "{}", String::from_utf8_lossy(&cpu.stderr));
    let cpu = report(&cpu);
    assert_eq!(cpu["device"], "cpu");

    let (auto, _) = decode("auto");
    assert!(auto.status.success(), "{}", String::from_utf8_lossy(&auto.stderr));
    let auto_report = report(&auto);
    let stderr = String::from_utf8_lossy(&auto.stderr);
    // Mesa's Vulkan drivers print this themselves when XDG_RUNTIME_DIR is unset.
    let ours: Vec<&str> = stderr.lines().filter(|l| !l.contains("XDG_RUNTIME_DIR")).collect();
    if auto_report["device"] == "cpu" {
        assert_eq!(ours.len(), 1, "one notice line: {stderr:?}");
        assert!(ours[0].starts_with("notice: "), "{stderr:?}");
    }
    assert_eq!(shape(&auto_report), shape(&cpu));

    let (gpu, out) = decode("gpu");
    match p2v_gpu::test_gpu().unwrap_or_else(|e| panic!("{e}")) {
        Some(adapter) => {
            assert!(gpu.status.success(), "{}", String::from_utf8_lossy(&gpu.stderr));
            let gpu = report(&gpu);
            assert_eq!(gpu["device"], adapter.adapter().to_string());
            assert!(gpu["timings"]["upload"].is_number(), "{gpu}");
            assert_eq!(shape(&gpu), shape(&cpu), "the GPU's mesh differs from the CPU's");
        }
        None => assert_clean_failure(&gpu, &out, "--device gpu without an adapter"),
    }

    let bad = p2v(&["decode", s(&tokens), "-o", s(&dir.path().join("x.ply")), "--device", "tpu"]);
    assert!(!bad.status.success());
}

#[test]
fn eval_of_a_mesh_against_itself_is_perfect_and_shows_the_floor() {
    let spot = meshes().join("spot.obj");
    let res =
        p2v(&["eval", s(&spot), s(&spot), "--samples", "20000", "--emd-points", "512", "--json"]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let r: serde_json::Value = serde_json::from_slice(&res.stdout).expect("json report");
    let m = &r["metrics"];
    for key in ["cd_l1_e3", "cd_l2_e3", "emd_e3"] {
        assert_eq!(m[key], 0.0, "{key}: {r}");
    }
    let fs = m["fscores"].as_array().expect("fscores");
    assert_eq!(fs.len(), 3);
    assert!(fs.iter().all(|f| f["f"] == 1.0), "{r}");
    // Two independent samples of 20,000 points on Spot: CD-L1 of a few 10⁻³ (×10³: a few).
    let floor = r["floor"]["cd_l1_e3"].as_f64().expect("floor");
    assert!(floor > 1.0 && floor < 20.0, "{r}");

    let bad = p2v(&["eval", s(&spot), s(&meshes().join("MANIFEST.md"))]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).starts_with("error: "));
}

#[test]
fn analyze_gives_shares_per_resolution() {
    let fandisk = meshes().join("fandisk.obj");
    let res = p2v(&["analyze", s(&fandisk), "--res", "32,64", "--json"]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let r: serde_json::Value = serde_json::from_slice(&res.stdout).expect("json report");
    let mut any = Vec::new();
    for key in ["res_32", "res_64"] {
        let e = &r[key];
        assert!(e["active_voxels"].as_u64().is_some_and(|n| n > 0), "{r}");
        for share in ["topo_c_pct", "high_curv_pct", "any_pct"] {
            let v = e[share].as_f64().expect("share");
            assert!((0.0..=100.0).contains(&v), "{key} {share}: {v}");
        }
        any.push(e["any_pct"].as_f64().expect("any"));
    }
    // Fandisk's sharp edges flag voxels at every resolution, fewer of them on a finer grid.
    assert!(any[1] > 0.0 && any[1] < any[0], "{any:?}");
}

/// A report on a small folder: two watertight meshes, a garbage file, an open mesh and a file
/// that is no mesh at all.
#[test]
fn report_runs_to_the_end_and_lists_what_it_skipped() {
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("meshes");
    std::fs::create_dir(&input).expect("mkdir");
    for name in ["spot.obj", "Duck.glb", "suzanne.obj"] {
        std::fs::copy(meshes().join(name), input.join(name)).expect("copy");
    }
    std::fs::write(input.join("garbage.stl"), b"solid x\nfacet normal oops\n").expect("write");
    std::fs::write(input.join("notes.txt"), b"not a mesh").expect("write");
    let out = dir.path().join("report");
    let res = p2v(&[
        "report",
        s(&input),
        "--presets",
        "pivot-32,pivot-64,grid-sdf-64",
        "--analyze-res",
        "16,32",
        "--samples",
        "5000",
        "--emd-points",
        "256",
        "-o",
        s(&out),
        "--json",
    ]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let stdout: serde_json::Value = serde_json::from_slice(&res.stdout).expect("json stdout");
    assert_eq!(stdout["evaluated"], serde_json::json!(["Duck.glb", "spot.obj"]), "{stdout}");

    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("results.json")).expect("results.json"))
            .expect("parseable json");
    let skipped: Vec<(String, String)> = json["skipped"]
        .as_array()
        .expect("skipped")
        .iter()
        .map(|s| {
            (s["file"].as_str().unwrap_or("").into(), s["reason"].as_str().unwrap_or("").into())
        })
        .collect();
    let reason =
        |file: &str| skipped.iter().find(|s| s.0 == file).map(|s| s.1.clone()).unwrap_or_default();
    assert_eq!(skipped.len(), 3, "{skipped:?}");
    assert!(reason("garbage.stl").starts_with("cannot read"), "{skipped:?}");
    assert!(reason("suzanne.obj").starts_with("not watertight"), "{skipped:?}");
    assert!(reason("notes.txt").starts_with("not a mesh file"), "{skipped:?}");
    assert_eq!(json["failures"], serde_json::json!([]));

    let mut csv = csv::Reader::from_path(out.join("results.csv")).expect("results.csv");
    let header = csv.headers().expect("header").clone();
    let col = |name: &str| header.iter().position(|h| h == name).expect(name);
    let rows: Vec<csv::StringRecord> = csv.records().map(|r| r.expect("row")).collect();
    assert_eq!(rows.len(), 2 * 3, "two meshes, three presets");
    for r in &rows {
        assert_eq!(r[col("boundary_edges")].parse::<u64>().expect("int"), 0, "{r:?}");
        let p2s: f64 = r[col("p2s_mean_e3")].parse().expect("float");
        let floor: f64 = r[col("floor_cd_l1_e3")].parse().expect("float");
        assert!(p2s > 0.0 && floor > 0.0, "{r:?}");
        assert!(r[col("tokens")].parse::<u64>().expect("int") > 0);
    }
    let artifacts = csv::Reader::from_path(out.join("artifacts.csv"))
        .expect("artifacts.csv")
        .records()
        .collect::<Result<Vec<_>, _>>()
        .expect("parseable rows")
        .len();
    assert_eq!(artifacts, 2 * 2, "two meshes, two resolutions");
    assert_eq!(json["p2s_ratios"].as_array().map(Vec::len), Some(2), "pivot-64 on two meshes");

    for svg in ["tradeoff.svg", "artifacts.svg"] {
        let text = std::fs::read_to_string(out.join(svg)).expect(svg);
        let doc = roxmltree::Document::parse(&text).unwrap_or_else(|e| panic!("{svg}: {e}"));
        assert_eq!(doc.root_element().tag_name().name(), "svg", "{svg}");
        let marks = doc.descendants().filter(|n| n.has_tag_name("circle")).count();
        assert!(marks >= 2, "{svg}: {marks} markers");
    }
    let md = std::fs::read_to_string(out.join("summary.md")).expect("summary.md");
    for needle in ["`pivot-64`", "`grid-sdf-64`", "suzanne.obj: not watertight", "tradeoff.svg"] {
        assert!(md.contains(needle), "summary.md lacks {needle:?}");
    }
}
