//! `p2v batch` on real and broken files, killed and resumed; `p2v watertight`; the sign mode
//! `encode` picks for meshes that are not watertight.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use p2v_core::encode::pivot::SignMode;
use p2v_core::{DecodeOptions, Preset, Stages, decode::decode_with};
use p2v_core::{ErrorKind, TokenSet};

use super::{meshes, p2v, s};

/// Presets every shared mesh must go through with `--watertight`; those this build does not
/// know yet (`pyramid-512` arrives with the pyramid) are reported and left out.
const WATERTIGHT_PRESETS: [&str; 2] = ["pivot-256", "pyramid-512"];
/// The meshes whose converted surface keeps gaps narrower than a token voxel between parts
/// (wheels in wheel arches, gear teeth): their decode at 256 still has boundary edges
/// (CesiumMilkTruck.glb 138, cycloidal.ply 378), and `--check` fails them with that reason.
/// Any other mesh failing is a regression.
const KNOWN_HARD: [&str; 2] = ["CesiumMilkTruck.glb", "cycloidal.ply"];

/// The shared mesh files, sorted.
fn shared_meshes() -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(meshes())
        .expect("meshes")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !n.ends_with(".md") && !n.ends_with(".json"))
        .collect();
    names.sort();
    names
}

/// The `.p2v` files under `dir` (recursively) with their bytes, by relative path.
fn outputs(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(dir).expect("read dir").filter_map(|e| e.ok()) {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else if p.extension().is_some_and(|x| x == "p2v") {
                let rel = p.strip_prefix(root).expect("under root").to_path_buf();
                out.insert(rel, std::fs::read(&p).expect("read output"));
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// Every file name under `dir`, recursively (temporary files included).
fn all_files(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).expect("read dir").filter_map(|e| e.ok()) {
        if e.path().is_dir() {
            out.extend(all_files(&e.path()));
        } else {
            out.push(e.file_name().to_string_lossy().into_owned());
        }
    }
    out
}

/// The lines of a `failures.jsonl`, parsed.
fn failures(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .expect("failures file")
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect()
}

fn report(out: &std::process::Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("no JSON report ({e}): {}", String::from_utf8_lossy(&out.stderr))
    })
}

#[test]
fn every_shared_mesh_goes_through_batch_watertight_and_decodes_closed() {
    let names = shared_meshes();
    for preset in WATERTIGHT_PRESETS {
        if preset.parse::<Preset>().is_err() {
            println!("{preset}: not a preset of this build, left out");
            continue;
        }
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("tokens");
        let res = p2v(&[
            "batch",
            s(&meshes()),
            "-o",
            s(&out),
            "--preset",
            preset,
            "--watertight",
            "--check",
            "--json",
        ]);
        let summary = report(&res);
        let failed = failures(&out.join("failures.jsonl"));
        let failed_inputs: Vec<&str> = failed.iter().filter_map(|f| f["input"].as_str()).collect();
        for f in &failed {
            println!("{preset}: failed with a reason: {f}");
            assert!(f["error"].as_str().is_some_and(|e| !e.is_empty()), "no reason: {f}");
            let input = f["input"].as_str().unwrap_or_default();
            assert!(KNOWN_HARD.contains(&input), "{preset}: {input} failed: {f}");
        }
        assert_eq!(res.status.success(), failed.is_empty(), "{summary}");
        let tokens = outputs(&out);
        let mut problems = Vec::new();
        for name in &names {
            let rel = PathBuf::from(name).with_extension("p2v");
            let Some(bytes) = tokens.get(&rel) else {
                if !failed_inputs.contains(&name.as_str()) {
                    problems.push(format!("{name}: no output and no failure line"));
                }
                continue;
            };
            let set = TokenSet::from_bytes(bytes).expect("valid token file");
            assert!(set.meta.watertight.is_some(), "{name}: conversion not recorded");
            assert_eq!(set.meta.pivot.sign, SignMode::Pseudonormal, "{name}");
            let decoded = decode_with(&set, &DecodeOptions::default(), &mut Stages::default())
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            let topo = decoded.mesh.topology();
            println!(
                "{preset} {name:<20} {:>8} tokens, decoded {:>8} triangles, {} components, euler {}",
                set.len(),
                topo.triangles,
                topo.components,
                topo.euler
            );
            if !topo.is_watertight() {
                problems.push(format!(
                    "{name}: decode has {} boundary, {} non-manifold edges",
                    topo.boundary_edges, topo.non_manifold_edges
                ));
            }
        }
        assert!(problems.is_empty(), "{preset}: {problems:#?}");
        assert_eq!(summary["encoded"].as_u64(), Some((names.len() - failed.len()) as u64));
    }
}

/// A folder of good copies of real meshes and corrupted files; returns (good, bad) names.
fn mixed_folder(dir: &Path, copies: usize) -> (Vec<String>, Vec<String>) {
    let mut good = Vec::new();
    let spot = std::fs::read(meshes().join("spot.obj")).expect("spot");
    for i in 0..copies {
        let name = format!("spot-{i:02}.obj");
        // Each copy differs by a comment, so each has its own hash.
        let mut bytes = format!("# copy {i}\n").into_bytes();
        bytes.extend_from_slice(&spot);
        std::fs::write(dir.join(&name), bytes).expect("write copy");
        good.push(name);
    }
    std::fs::create_dir_all(dir.join("sub")).expect("sub");
    std::fs::copy(meshes().join("Duck.glb"), dir.join("sub/Duck.glb")).expect("duck");
    good.push("sub/Duck.glb".into());
    let igea = std::fs::read(meshes().join("igea.ply")).expect("igea");
    let bad: [(&str, &[u8]); 4] = [
        ("truncated.ply", &igea[..igea.len() / 2]),
        ("garbage.glb", b"glTF\x02\x00\x00\x00garbage garbage garbage"),
        ("empty.stl", b""),
        ("no-faces.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"),
    ];
    for (name, bytes) in bad {
        std::fs::write(dir.join(name), bytes).expect("write bad");
    }
    good.sort();
    (good, bad.iter().map(|b| b.0.to_string()).collect())
}

#[test]
fn batch_survives_bad_files_and_kill_9_and_resumes_without_redoing_work() {
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("in");
    let out = dir.path().join("out");
    std::fs::create_dir_all(&input).expect("in");
    let (good, bad) = mixed_folder(&input, 12);
    let args = ["batch", s(&input), "-o", s(&out), "--preset", "pivot-256", "--jobs", "1"];

    // Run 1, killed with SIGKILL as soon as the first token file appears.
    let mut child = Command::new(env!("CARGO_BIN_EXE_p2v"))
        .args(args)
        .arg("--quiet")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn p2v batch");
    let start = Instant::now();
    while outputs_if_any(&out).is_empty() {
        assert!(start.elapsed() < Duration::from_secs(300), "no output after 5 minutes");
        assert!(child.try_wait().expect("poll").is_none(), "batch ended before the kill");
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(child.try_wait().expect("poll").is_none(), "batch ended before the kill");
    child.kill().expect("kill -9");
    child.wait().expect("reap");
    let before = outputs(&out);
    assert!(!before.is_empty() && before.len() < good.len(), "{} outputs", before.len());
    let stamps: BTreeMap<PathBuf, std::time::SystemTime> = before
        .keys()
        .map(|rel| {
            (
                rel.clone(),
                std::fs::metadata(out.join(rel)).expect("meta").modified().expect("mtime"),
            )
        })
        .collect();
    // What a kill in the middle of a write leaves, planted so that the test does not depend on
    // the timing of the kill: a temporary file beside a missing output, and one beside an
    // output that is torn (not a valid token file).
    std::fs::write(out.join(".spot-11.p2v.Ab12Cd.tmp"), b"half a file").expect("plant tmp");
    std::fs::write(out.join(".spot-10.p2v.Zz99Yy.tmp"), b"half a file").expect("plant tmp");
    std::fs::write(out.join("spot-10.p2v"), b"not a token file").expect("plant torn");
    std::thread::sleep(Duration::from_millis(20));

    // Run 2 finishes the rest.
    let res = p2v(&[&args[..], &["--json"]].concat());
    assert!(!res.status.success(), "bad files must make the exit code non-zero");
    let summary = report(&res);
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(stderr.contains("4 of 17 files failed"), "{stderr}");
    let kept = before.keys().filter(|k| k.as_path() != Path::new("spot-10.p2v")).count();
    assert_eq!(summary["up_to_date"].as_u64(), Some(kept as u64), "{summary}");
    assert_eq!(summary["encoded"].as_u64(), Some((good.len() - kept) as u64), "{summary}");
    assert_eq!(summary["failed"].as_u64(), Some(bad.len() as u64), "{summary}");
    for (rel, stamp) in &stamps {
        if rel.as_path() != Path::new("spot-10.p2v") {
            let now = std::fs::metadata(out.join(rel)).expect("meta").modified().expect("mtime");
            assert_eq!(&now, stamp, "{}: rewritten", rel.display());
        }
    }
    let after = outputs(&out);
    for name in &good {
        let rel = PathBuf::from(name).with_extension("p2v");
        let bytes = after.get(&rel).unwrap_or_else(|| panic!("{name}: no output"));
        TokenSet::from_bytes(bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    assert_eq!(after.len(), good.len(), "no outputs for bad files");
    let leftovers: Vec<String> =
        all_files(&out).into_iter().filter(|n| n.ends_with(".tmp")).collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");

    let listed = failures(&out.join("failures.jsonl"));
    let mut names: Vec<&str> = listed.iter().filter_map(|f| f["input"].as_str()).collect();
    names.sort();
    let mut want: Vec<&str> = bad.iter().map(String::as_str).collect();
    want.sort();
    assert_eq!(names, want);
    for f in &listed {
        assert!(f["error"].as_str().is_some_and(|e| !e.is_empty()), "{f}");
        assert!(f["kind"].as_str().is_some_and(|k| !k.is_empty()), "{f}");
    }
    let kinds: Vec<&str> = listed.iter().filter_map(|f| f["kind"].as_str()).collect();
    assert!(kinds.contains(&ErrorKind::MeshFormat.to_string().as_str()), "{kinds:?}");

    // Run 3 has nothing left to do but the bad files.
    let again = report(&p2v(&[&args[..], &["--json"]].concat()));
    assert_eq!(again["encoded"].as_u64(), Some(0), "{again}");
    assert_eq!(again["up_to_date"].as_u64(), Some(good.len() as u64), "{again}");
}

/// [`outputs`] of a folder that may not exist yet.
fn outputs_if_any(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    if dir.is_dir() { outputs(dir) } else { BTreeMap::new() }
}

#[test]
fn batch_outputs_do_not_depend_on_jobs_threads_or_shards() {
    let dir = tempfile::tempdir().expect("tempdir");
    let list = dir.path().join("list.txt");
    let names = ["spot.obj", "fandisk.obj", "teapot.obj", "suzanne.obj", "Duck.glb"];
    let lines: Vec<String> = names.iter().map(|n| meshes().join(n).display().to_string()).collect();
    std::fs::write(&list, format!("# shared meshes\n{}\n\n", lines.join("\n"))).expect("list");
    let run = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let res =
            p2v(&[&["batch", s(&list), "-o", s(&out), "--res", "128", "--quiet"], extra].concat());
        assert!(res.status.success(), "{name}: {}", String::from_utf8_lossy(&res.stderr));
        outputs(&out)
    };
    let one = run("jobs1", &["--jobs", "1", "--threads", "1"]);
    assert_eq!(one.len(), names.len());
    let two = run("jobs2", &["--jobs", "2", "--threads", "2"]);
    assert_eq!(one, two, "--jobs 1 and --jobs 2 differ");
    let mut sharded = run("shards", &["--shard", "0/2"]);
    let first = sharded.len();
    sharded.extend(run("shards", &["--shard", "1/2"]));
    assert_eq!((first, sharded.len()), (3, names.len()), "shards split the sorted list");
    assert_eq!(one, sharded, "shards differ from one run");
}

#[test]
fn encode_picks_winding_signs_for_open_meshes_and_says_so() {
    let dir = tempfile::tempdir().expect("tempdir");
    let teapot = meshes().join("teapot.obj");
    let encode = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let res = p2v(&[&["encode", s(&teapot), "-o", s(&out), "--res", "64"], extra].concat());
        assert!(res.status.success(), "{name}: {}", String::from_utf8_lossy(&res.stderr));
        let notes: Vec<String> = String::from_utf8_lossy(&res.stderr)
            .lines()
            .filter(|l| l.starts_with("note:"))
            .map(str::to_string)
            .collect();
        (TokenSet::read(&out).expect("tokens").meta, notes)
    };
    let (meta, notes) = encode("auto.p2v", &["--json"]);
    assert_eq!(meta.pivot.sign, SignMode::Winding);
    assert_eq!(notes.len(), 1, "{notes:?}");
    assert!(notes[0].contains("not watertight") && notes[0].contains("--watertight"), "{notes:?}");
    let (meta, notes) = encode("chosen.p2v", &["--sign", "pseudonormal", "--json"]);
    assert_eq!((meta.pivot.sign, notes.len()), (SignMode::Pseudonormal, 0));
    let (meta, notes) = encode("closed.p2v", &["--watertight", "--json"]);
    assert_eq!((meta.pivot.sign, notes.len()), (SignMode::Pseudonormal, 0));
    // The conversion runs at half the tokens' resolution, 1.5 token voxels out.
    assert_eq!(meta.watertight.map(|w| (w.res, w.offset)), Some((32, 0.75)));
    let spot = meshes().join("spot.obj");
    let out = dir.path().join("spot.p2v");
    let res = p2v(&["encode", s(&spot), "-o", s(&out), "--res", "64", "--json"]);
    assert!(!String::from_utf8_lossy(&res.stderr).contains("note:"), "watertight input");
}

/// Issue 15: what a reader tolerated reaches the user as `warning:` lines, the weld tolerance
/// is a flag, and `watertight` keeps every part unless `--largest-only`.
#[test]
fn warnings_weld_tolerance_and_components_reach_the_command_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let obj = dir.path().join("two.obj");
    // Two closed tetrahedra apart; one corner of the first repeated with float noise, and a
    // material file that is not there.
    let mut text = String::from("mtllib gone.mtl\n");
    for x in [0.0, 3.0] {
        text += &format!("v {x} 0 0\nv {} 0 0\nv {x} 1 0\nv {x} 0 1\n", x + 1.0);
    }
    text += "v -2.7e-16 0 0\nf 9 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n";
    text += "f 5 7 6\nf 5 6 8\nf 5 8 7\nf 6 7 8\n";
    std::fs::write(&obj, text).expect("write obj");
    let info = |extra: &[&str]| {
        let res = p2v(&[&["info", s(&obj), "--json"], extra].concat());
        assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
        (report(&res), String::from_utf8_lossy(&res.stderr).into_owned())
    };
    let (r, stderr) = info(&[]);
    assert!(stderr.starts_with("warning: ") && stderr.contains("mtllib gone.mtl"), "{stderr}");
    assert_eq!(r["read"]["warnings"].as_array().map(Vec::len), Some(1), "{r}");
    assert_eq!(r["clean"]["welded_near_vertices"], 1, "{r}");
    assert_eq!(r["cleaned"]["watertight"], true, "{r}");
    let (r, _) = info(&["--weld-tolerance", "0"]);
    assert_eq!(r["cleaned"]["watertight"], false, "{r}");

    let out = dir.path().join("two.ply");
    for (flags, components) in [(&[][..], 2), (&["--largest-only"][..], 1)] {
        let res =
            p2v(&[&["watertight", s(&obj), "-o", s(&out), "--res", "64", "--json"][..], flags]
                .concat());
        assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
        assert_eq!(report(&res)["mesh"]["components"], components, "{flags:?}");
    }
}

#[test]
fn watertight_command_closes_an_open_mesh() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("teapot.ply");
    let res = p2v(&[
        "watertight",
        s(&meshes().join("teapot.obj")),
        "-o",
        s(&out),
        "--res",
        "64",
        "--json",
    ]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let r = report(&res);
    assert_eq!(r["input_mesh"]["watertight"], false, "{r}");
    assert_eq!(r["mesh"]["watertight"], true, "{r}");
    assert_eq!(r["mesh"]["components"], 1, "{r}");
    let mesh = p2v_core::io::read_mesh(&out).expect("written mesh");
    assert!(mesh.topology().is_watertight());
    for bad in [&["--res", "8"][..], &["--offset", "0.4"][..]] {
        let o = dir.path().join("x.ply");
        let res =
            p2v(&[&["watertight", s(&meshes().join("teapot.obj")), "-o", s(&o)], bad].concat());
        assert!(!res.status.success() && !o.exists(), "{bad:?}");
    }
}

#[test]
fn work_over_the_memory_limit_is_refused_up_front_with_the_estimate() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("spot.p2v");
    let spot = meshes().join("spot.obj");
    let res = p2v(&["encode", s(&spot), "-o", s(&out), "--res", "2048", "--max-memory", "64M"]);
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success() && !out.exists(), "{stderr}");
    // The estimate is only in the message of the up-front check.
    assert!(stderr.contains("would need about") && stderr.contains("64.0 MiB"), "{stderr}");
    let res = p2v(&[
        "watertight",
        s(&spot),
        "-o",
        s(&dir.path().join("w.ply")),
        "--res",
        "2048",
        "--max-memory",
        "64M",
    ]);
    assert!(String::from_utf8_lossy(&res.stderr).contains("would need about"));
}
