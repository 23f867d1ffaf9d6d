//! The decoder on the CPU and on the GPU, stage by stage, at 256, 512 and 1024 (criterion),
//! then a side-by-side table of the median stage times.
//!
//! `cargo bench -p p2v-benches --bench devices` (or `benches/gpu_vs_cpu.sh`). The GPU is the
//! adapter `P2V_ADAPTER` names, else the best one there is, lavapipe included; without one only
//! the CPU runs. `P2V_BENCH_RES=256,512` picks the resolutions, `P2V_BENCH_MESH` the mesh.
//!
//! A stage cannot run alone on the GPU (its buffers come from the stages before it), so every
//! measured iteration is one whole decode, and a stage's benchmark reports that stage's wall
//! time within it (`Stages` times each stage with the device idle at its end). The decodes of
//! one device and resolution are shared by its stage benchmarks: each stage reads the times of
//! the same runs, and more runs are made when a benchmark asks for them.
//!
//! Stages, the same names on both devices: `lift`; `field` (on the GPU, `field` plus `crack
//! closing`, which the CPU does inside its field stage); `marching cubes`; and `decode`, their
//! sum: lifting + field + marching cubes, the speed target (excluding the upload of
//! tokens, which only the GPU has and which is reported apart). No stage prunes the mesh.

use std::cell::RefCell;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, SamplingMode};
use p2v_benches::mesh_name;
use p2v_core::TokenSet;
use p2v_core::{DecodeOptions, EncodeOptions, Preset, StageTime, Stages, encode::encode_with};
use p2v_gpu::{AdapterKinds, Decoder, Gpu};
use p2v_tests::load;

/// Benchmarked stages: a name and the pipeline stages it sums.
const STAGES: [(&str, &[&str]); 5] = [
    ("upload", &["upload"]),
    ("lift", &["lift"]),
    ("field", &["field", "crack closing"]),
    ("marching cubes", &["marching cubes"]),
    ("decode", &["lift", "field", "crack closing", "marching cubes"]),
];

/// Decodes of one device and resolution, each with its stage times.
struct Runs<'a> {
    decoder: &'a Decoder,
    tokens: &'a TokenSet,
    runs: RefCell<Vec<Vec<StageTime>>>,
}

impl Runs<'_> {
    /// Seconds of `stages` in run `i`, decoding more runs as needed.
    fn seconds(&self, i: usize, stages: &[&str]) -> f64 {
        while self.runs.borrow().len() <= i {
            let mut times = Stages::default();
            self.decoder
                .decode(self.tokens, &DecodeOptions::default(), &mut times)
                .expect("decode");
            self.runs.borrow_mut().push(times.times);
        }
        self.runs.borrow()[i].iter().filter(|t| stages.contains(&t.stage)).map(|t| t.seconds).sum()
    }

    /// The median over the runs made so far.
    fn median(&self, stages: &[&str]) -> f64 {
        let n = self.runs.borrow().len();
        let mut all: Vec<f64> = (0..n).map(|i| self.seconds(i, stages)).collect();
        all.sort_by(f64::total_cmp);
        all.get(n / 2).copied().unwrap_or(f64::NAN)
    }
}

fn resolutions() -> Vec<u32> {
    std::env::var("P2V_BENCH_RES")
        .unwrap_or_else(|_| "256,512,1024".into())
        .split(',')
        .map(|r| r.trim().parse().expect("P2V_BENCH_RES: resolutions separated by commas"))
        .collect()
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    let name = mesh_name();
    let mesh = load(&name);
    let gpu = Gpu::open(AdapterKinds::Any).expect("open the GPU");
    let mut decoders = vec![("cpu".to_string(), Decoder::Cpu)];
    match gpu {
        Some(gpu) => decoders.push((gpu.adapter().to_string(), Decoder::Gpu(Box::new(gpu)))),
        None => eprintln!("no Vulkan adapter: benchmarking the CPU only"),
    }
    let mut table = Vec::new();
    for res in resolutions() {
        let opts = EncodeOptions { preset: Preset::Pivot { res }, ..EncodeOptions::default() };
        let tokens =
            encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode").tokens;
        let mut medians = Vec::new();
        for (device, decoder) in &decoders {
            let runs = Runs { decoder, tokens: &tokens, runs: RefCell::new(Vec::new()) };
            // One decode first: pipelines and allocations warm, not measured.
            runs.seconds(0, &[]);
            runs.runs.borrow_mut().clear();
            let label = if matches!(decoder, Decoder::Cpu) { "cpu" } else { "gpu" };
            let mut g = c.benchmark_group(format!("decode-{label}/{name}"));
            g.sampling_mode(SamplingMode::Flat)
                .sample_size(10)
                .warm_up_time(Duration::from_nanos(1))
                .measurement_time(Duration::from_nanos(1));
            for (stage, parts) in STAGES {
                if label == "cpu" && stage == "upload" {
                    continue;
                }
                let next = RefCell::new(0usize);
                g.bench_function(BenchmarkId::new(stage, res), |b| {
                    b.iter_custom(|iters| {
                        let mut total = 0.0;
                        for _ in 0..iters {
                            let i = *next.borrow();
                            total += runs.seconds(i, parts);
                            *next.borrow_mut() += 1;
                        }
                        Duration::from_secs_f64(total)
                    })
                });
            }
            g.finish();
            medians.push((device.clone(), STAGES.map(|(_, parts)| runs.median(parts))));
        }
        table.push((res, tokens.len(), medians));
    }
    c.final_summary();
    print_table(&name, &table);
}

/// One resolution: its token count and, per device, the median seconds of every stage.
type Row = (u32, usize, Vec<(String, [f64; 5])>);

fn print_table(name: &str, table: &[Row]) {
    println!("\nmedian seconds per stage, {name}, pivot-R tokens decoded at R");
    for (res, tokens, medians) in table {
        println!("\nres {res} ({tokens} tokens)");
        for (label, (device, _)) in ["cpu", "gpu"].iter().zip(medians) {
            println!("  {label}: {device}");
        }
        println!("  {:<16}{:>10}{:>10}{:>10}", "stage", "cpu", "gpu", "cpu/gpu");
        for (s, (stage, _)) in STAGES.iter().enumerate() {
            let cell = |d: usize| match medians.get(d).map(|m| m.1[s]) {
                Some(x) if x > 0.0 => format!("{x:>10.4}"),
                _ => format!("{:>10}", "-"),
            };
            let ratio = match (medians.first(), medians.get(1)) {
                (Some(c), Some(g)) if c.1[s] > 0.0 && g.1[s] > 0.0 => {
                    format!("{:>9.2}x", c.1[s] / g.1[s])
                }
                _ => String::new(),
            };
            println!("  {stage:<16}{}{}{ratio}", cell(0), cell(1));
        }
    }
}
