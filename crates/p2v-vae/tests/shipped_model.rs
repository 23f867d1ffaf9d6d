//! The shipped model against the test vectors PyTorch computed at export time
//! (`models/vae-small/test_vectors.safetensors`): the block cut of `test_tokens.p2v` (a
//! multi-level file with blocks of 8³, 16³ and 32³) bit for bit, and ONNX Runtime's encoder and
//! decoder outputs within a named tolerance. Also: thread count and batch size do not change the
//! latents, and tokens survive the latent file.

use std::path::{Path, PathBuf};

use p2v_core::TokenSet;
use p2v_vae::blocks::{Blocks, IN_CHANNELS};
use p2v_vae::codec::{decode_latents, encode_tokens};
use p2v_vae::latents::Latents;
use p2v_vae::model::VaeModel;
use safetensors::{Dtype, SafeTensors};

/// ONNX Runtime and PyTorch sum the convolutions in different orders; on outputs of order 1 the
/// float32 results differed by up to 1.2e-5 at export (the 32³ decoder), 1e-4 leaves room for
/// other CPUs' kernels while catching any real mismatch (a wrong weight moves outputs by 1e-2+).
const ORT_TOLERANCE: f32 = 1e-4;

fn model_dir() -> PathBuf {
    PathBuf::from(p2v_vae::SHIPPED_MODEL_DIR)
}

struct Vectors {
    bytes: Vec<u8>,
}

impl Vectors {
    fn load() -> Vectors {
        let path = model_dir().join("test_vectors.safetensors");
        Vectors {
            bytes: std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
        }
    }

    fn raw(&self, name: &str) -> (Dtype, Vec<usize>, Vec<u8>) {
        let st = SafeTensors::deserialize(&self.bytes).expect("test vectors");
        let t = st.tensor(name).unwrap_or_else(|_| panic!("no tensor {name}"));
        (t.dtype(), t.shape().to_vec(), t.data().to_vec())
    }

    fn f32s(&self, name: &str) -> Vec<f32> {
        let (d, _, b) = self.raw(name);
        assert_eq!(d, Dtype::F32, "{name}");
        b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    }

    fn ints(&self, name: &str) -> Vec<i64> {
        let (d, _, b) = self.raw(name);
        match d {
            Dtype::U8 => b.iter().map(|&x| i64::from(x)).collect(),
            Dtype::I8 => b.iter().map(|&x| i64::from(x as i8)).collect(),
            Dtype::I32 => b
                .chunks_exact(4)
                .map(|c| i64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                .collect(),
            Dtype::I64 => b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
            other => panic!("{name}: unexpected {other:?}"),
        }
    }
}

fn test_tokens() -> TokenSet {
    TokenSet::read(&model_dir().join("test_tokens.p2v")).expect("test tokens")
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn rust_block_cut_equals_the_python_cut_bit_for_bit() {
    let v = Vectors::load();
    let blocks = Blocks::cut(&test_tokens(), None).expect("cut");
    let index: Vec<i64> = blocks.index.iter().flat_map(|i| i.to_array()).map(i64::from).collect();
    assert_eq!(index, v.ints("cut_index"));
    assert_eq!(blocks.level.iter().map(|&l| i64::from(l)).collect::<Vec<_>>(), v.ints("cut_level"));
    assert_eq!(blocks.start.iter().map(|&s| s as i64).collect::<Vec<_>>(), v.ints("cut_start"));
    assert_eq!(blocks.local.iter().map(|&l| i64::from(l)).collect::<Vec<_>>(), v.ints("cut_local"));
    assert_eq!(blocks.signs.iter().map(|&s| i64::from(s)).collect::<Vec<_>>(), v.ints("cut_signs"));
    let offsets: Vec<u32> = blocks.offsets.iter().flatten().map(|x| x.to_bits()).collect();
    let want: Vec<u32> = v.f32s("cut_offsets").iter().map(|x| x.to_bits()).collect();
    assert_eq!(offsets, want);
    let mut stages: Vec<u32> = blocks.res.clone();
    stages.dedup();
    assert_eq!(stages, [8, 16, 32], "the test file holds all three stages");
    let model = VaeModel::open(&model_dir(), 1).expect("open the shipped model");
    for r in model.stages() {
        let ids = v.ints(&format!("block_ids_{r}"));
        let cube = (r as usize).pow(3);
        let mut dense = vec![0.0; ids.len() * IN_CHANNELS * cube];
        for (row, &b) in ids.iter().enumerate() {
            blocks.fill_dense(
                b as usize,
                &mut dense[row * IN_CHANNELS * cube..(row + 1) * IN_CHANNELS * cube],
            );
        }
        let want = v.f32s(&format!("blocks_{r}"));
        assert!(
            dense.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
            "dense blocks of {r}³"
        );
    }
}

#[test]
fn onnx_runtime_equals_pytorch_on_the_test_vectors() {
    let v = Vectors::load();
    let mut model = VaeModel::open(&model_dir(), 2).expect("open the shipped model");
    for r in model.stages() {
        let blocks = v.f32s(&format!("blocks_{r}"));
        let n = blocks.len() / (IN_CHANNELS * (r as usize).pow(3));
        let (mean, logvar) = model.encode(r, n, &blocks).expect("encode");
        let dm = max_diff(&mean, &v.f32s(&format!("mean_{r}")));
        let dl = max_diff(&logvar, &v.f32s(&format!("logvar_{r}")));
        let pred = model.decode(r, n, &v.f32s(&format!("mean_{r}"))).expect("decode");
        let dp = max_diff(&pred, &v.f32s(&format!("prediction_{r}")));
        println!("stage {r}: max |ort - torch| mean {dm:.2e} logvar {dl:.2e} prediction {dp:.2e}");
        assert!(dm <= ORT_TOLERANCE && dl <= ORT_TOLERANCE && dp <= ORT_TOLERANCE, "stage {r}");
    }
}

#[test]
fn latents_do_not_depend_on_threads_or_batch_size_and_survive_the_file() {
    let mut one = VaeModel::open(&model_dir(), 1).expect("model");
    let mut two = VaeModel::open(&model_dir(), 2).expect("model");
    // The test tokens' blocks (16 per axis) of the stages the model has.
    let all = test_tokens();
    let bpa = Some(16);
    let keep: Vec<bool> = all
        .levels
        .iter()
        .map(|&l| one.stages().contains(&(all.meta.levels[usize::from(l)] / 16)))
        .collect();
    fn pick<T: Copy>(v: &[T], keep: &[bool]) -> Vec<T> {
        v.iter().zip(keep).filter(|(_, k)| **k).map(|(x, _)| *x).collect()
    }
    let tokens = TokenSet {
        pivots: pick(&all.pivots, &keep),
        signs: pick(&all.signs, &keep),
        levels: pick(&all.levels, &keep),
        meta: all.meta.clone(),
        block_map: all.block_map.clone(),
    };
    assert!(!tokens.is_empty());
    let (a, runs) = encode_tokens(&mut one, "vae-small", &tokens, bpa, 64).expect("encode");
    for (threads, batch, what) in [
        (2, 64, "2 threads"),
        (1, 1, "batch 1"),
        (2, 3, "2 threads, batch 3"),
        (2, 1, "2 threads, batch 1"),
    ] {
        let model = if threads == 1 { &mut one } else { &mut two };
        let (b, _) = encode_tokens(model, "vae-small", &tokens, bpa, batch).expect("encode");
        println!("{what}: max difference {:e}", max_diff(&a.mean, &b.mean));
        assert!(a == b, "{what}");
    }
    assert_eq!(runs.iter().map(|r| r.blocks).sum::<usize>(), a.len());
    let back = Latents::from_bytes(&a.to_bytes().expect("bytes")).expect("parse");
    assert_eq!(back, a);
    let (t1, _) = decode_latents(&mut one, &a, 64).expect("decode");
    let (t2, _) = decode_latents(&mut two, &back, 3).expect("decode");
    assert!(!t1.is_empty());
    assert_eq!(t1, t2);
    assert_eq!(t1.meta.levels, tokens.meta.levels);
    assert_eq!(t1.meta.normalization, tokens.meta.normalization);
    // The test tokens are a pyramid: the decoded set carries the latents' block map.
    let map = t1.block_map.as_ref().expect("a pyramid's decode has a block map");
    assert_eq!(map.blocks(), 16);
    assert_eq!(t1.meta.block_voxels, Some(t1.meta.r_max / 16));
    // Every decoded token lies in a block of its own level.
    let blocks: std::collections::HashSet<([u32; 3], u8)> =
        a.blocks.iter().zip(&a.block_levels).map(|(b, &l)| (b.to_array(), l)).collect();
    for (p, &l) in t1.pivots.iter().zip(&t1.levels) {
        let r = t1.meta.levels[usize::from(l)];
        let res = r / a.meta.blocks_per_axis;
        let (voxel, _) = p2v_vae::blocks::voxel_and_offset(*p, r);
        assert!(blocks.contains(&((voxel / res).to_array(), l)), "token {p} of level {r}");
    }
}

#[test]
fn a_budgeted_pyramid_keeps_its_allocation_map_through_the_latents() {
    // pyramid-512's map has cells of 8 voxels at 512, four per edge of the VAE's macro-blocks.
    let mesh_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/meshes/spot.obj");
    let mesh = p2v_core::io::read_mesh(&mesh_path).expect("spot").clean().expect("clean").0;
    let opts = p2v_core::EncodeOptions {
        preset: "pyramid-512".parse().expect("preset"),
        ..p2v_core::EncodeOptions::default()
    };
    let all = p2v_core::encode(&mesh, &opts).expect("encode");
    assert_eq!(all.meta.block_voxels, Some(8));
    // Two slabs of macro-blocks (x in [-1/16, 1/16), map cells 28..36) keep the test short; the
    // decoded map is expected empty outside them.
    let keep: Vec<bool> = all.pivots.iter().map(|p| (-0.0625..0.0625).contains(&p.x)).collect();
    fn pick<T: Copy>(v: &[T], keep: &[bool]) -> Vec<T> {
        v.iter().zip(keep).filter(|(_, k)| **k).map(|(x, _)| *x).collect()
    }
    let source = all.block_map.clone().expect("a pyramid's map");
    let mut want = source.clone();
    for i in 0..want.as_slice().len() {
        if !(28..36).contains(&(i / (want.blocks() as usize).pow(2))) {
            want.set_flat(i, p2v_core::format::BlockMap::INACTIVE);
        }
    }
    let tokens = TokenSet {
        pivots: pick(&all.pivots, &keep),
        signs: pick(&all.signs, &keep),
        levels: pick(&all.levels, &keep),
        meta: all.meta.clone(),
        block_map: Some(source),
    };
    tokens.validate().expect("a subset of tokens fits the map");
    let mut model = VaeModel::open(&model_dir(), 2).expect("model");
    let (latents, runs) =
        encode_tokens(&mut model, "vae-small", &tokens, None, 64).expect("encode");
    assert_eq!(runs.iter().map(|r| r.res).collect::<Vec<_>>(), [32, 16, 8]);
    assert_eq!((latents.meta.blocks_per_axis, latents.meta.cells_per_axis), (16, Some(4)));
    let back = Latents::from_bytes(&latents.to_bytes().expect("bytes")).expect("parse");
    let (decoded, runs) = decode_latents(&mut model, &back, 64).expect("decode");
    // Every map cell with surface holds tokens of its level, so every cell is carried.
    assert_eq!(decoded.block_map, Some(want));
    assert_eq!(decoded.meta.block_voxels, Some(8));
    decoded.validate().expect("the decoded tokens fit the map");
    let dropped: usize = runs.iter().map(|r| r.dropped_tokens).sum();
    println!(
        "{} tokens, {} decoded, {dropped} dropped in other levels' cells",
        tokens.len(),
        decoded.len()
    );
    // A model that ignored its input's empty cells would spill tokens everywhere.
    assert!(dropped < decoded.len() / 10, "{dropped} of {} dropped", decoded.len());
}

#[test]
fn a_missing_model_is_a_clear_error() {
    let err = VaeModel::open(Path::new("/nonexistent/model"), 1).err().expect("no model");
    assert_eq!(err.kind(), p2v_core::ErrorKind::Model);
    assert!(err.to_string().contains("model.json"), "{err}");
}

#[test]
fn the_library_is_found_by_name_in_a_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    assert_eq!(p2v_vae::runtime::library_in(dir.path()), None);
    for name in [
        "libonnxruntime_providers_shared.so",
        "libonnxruntime.so.1.31.0",
        "libonnxruntime.so.1.32.0",
    ] {
        std::fs::write(dir.path().join(name), b"").expect("write");
    }
    let found = p2v_vae::runtime::library_in(dir.path()).expect("found");
    assert_eq!(found.file_name().and_then(|n| n.to_str()), Some("libonnxruntime.so.1.32.0"));
}
