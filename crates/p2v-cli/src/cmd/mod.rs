//! One module per subcommand, and the option groups and helpers they share.

pub mod analyze;
pub mod batch;
pub mod decode;
pub mod encode;
pub mod eval;
pub mod info;
pub mod rd;
pub mod report;
pub mod roundtrip;
pub mod vae;
pub mod watertight;

use std::path::Path;

use anyhow::Context;
use p2v_core::decode::field::{Averaging, CrackRule, FieldOptions};
use p2v_core::encode::pivot::SignMode;
use p2v_core::encode::policy::choose_sign;
use p2v_core::encode::pyramid::Score;
use p2v_core::encode::rd::Budget;
use p2v_core::eval::metrics::MetricOptions;
use p2v_core::geom::grid::Grid;
use p2v_core::repair::watertight::{Components, WatertightOptions};
use p2v_core::{CleanReport, TokenSet, Topology, TriMesh, io};
use p2v_core::{DecodeOptions, EncodeOptions, Preset, Stages};
use p2v_gpu::{Decoder, DeviceChoice};

use crate::Global;
use crate::report::Report;

/// How to tokenize.
#[derive(Debug, clap::Args)]
pub struct EncodeArgs {
    /// Token layout: pivot-R (one grid of resolution R, e.g. pivot-256, pivot-512), or a
    /// pyramid of macro-blocks at several resolutions: pyramid-512 (levels 128,256,512, the
    /// least estimated error for a budget of 0.2 of pivot-512's tokens), pyramid-512-paper
    /// (the paper's shares 0.85,0.10,0.05) or pyramid-1024 (128,256,512,1024;
    /// 0.50,0.35,0.12,0.03).
    #[arg(long, default_value = "pivot-512", value_name = "NAME")]
    preset: String,
    /// Shorthand for --preset pivot-R.
    #[arg(long, value_name = "R", conflicts_with_all = ["preset", "levels", "ratios", "budget"])]
    res: Option<u32>,
    /// Pyramid levels, ascending resolutions, e.g. 128,256,512 (with --ratios, or the ratios of
    /// a pyramid --preset with as many levels).
    #[arg(long, value_name = "R,R,...", value_delimiter = ',')]
    levels: Option<Vec<u32>>,
    /// Pyramid ratios: share of the macro-blocks per level, coarsest first, summing to 1.
    #[arg(long, value_name = "F,F,...", value_delimiter = ',', conflicts_with = "budget")]
    ratios: Option<Vec<f64>>,
    /// Pyramid token budget, instead of fixed shares: a token count (e.g. 120000) or a share of
    /// the finest level's tokens on every block (e.g. 0.15 of pivot-512's); each block takes
    /// the level that minimizes the estimated error for it (rate–distortion optimization).
    #[arg(long, value_name = "N|F")]
    budget: Option<String>,
    /// How a pyramid ranks its blocks: error (how far from zero the field that the decoder lifts
    /// from the coarsest tokens is on the surface in each block) or paper (the paper's curvature
    /// and normal score).
    #[arg(long, value_enum, default_value_t = ScoreArg::Error, value_name = "SCORE")]
    score: ScoreArg,
    /// Weight of the curvature's spread in the paper's score.
    #[arg(long, value_name = "W", default_value_t = 0.5)]
    lambda_var: f64,
    /// Weight of the curvature gradient across blocks in the paper's score.
    #[arg(long, value_name = "W", default_value_t = 0.3)]
    lambda_grad: f64,
    /// Weight of the normal deviation in the paper's score.
    #[arg(long, value_name = "W", default_value_t = 3.0)]
    lambda_n: f64,
    /// Free space around the mesh in the unit cube, in normalized units (default 1/64).
    #[arg(long, value_name = "M")]
    margin: Option<f64>,
    /// Inside/outside signs: pseudonormal (exact on watertight meshes) or winding (generalized
    /// winding number, for open or self-intersecting meshes). Default: pseudonormal for
    /// watertight meshes, winding for the others.
    #[arg(long, value_enum, value_name = "MODE")]
    sign: Option<SignArg>,
    /// Convert the mesh into a watertight one first (as `p2v watertight` does).
    #[arg(long)]
    watertight: bool,
    #[command(flatten)]
    conversion: ConversionArgs,
}

/// The sign modes on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SignArg {
    /// Angle-weighted pseudonormals, repaired by the winding number where neighbours disagree.
    Pseudonormal,
    /// The generalized winding number of every voxel centre.
    Winding,
}

/// The pyramid scores on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ScoreArg {
    /// The error of the coarsest tokens' lifted field on the surface, per block.
    Error,
    /// The paper's curvature and normal score.
    Paper,
}

impl From<SignArg> for SignMode {
    fn from(s: SignArg) -> SignMode {
        match s {
            SignArg::Pseudonormal => SignMode::Pseudonormal,
            SignArg::Winding => SignMode::Winding,
        }
    }
}

/// How `--watertight` converts a mesh before encoding.
#[derive(Debug, clap::Args)]
pub struct ConversionArgs {
    /// Grid resolution of the watertight conversion (default: the tokens' finest level).
    #[arg(long, value_name = "R")]
    watertight_res: Option<u32>,
    /// Distance of the converted surface from the input, in voxels of the conversion grid
    /// (default 1.5 voxels of the coarsest token level: thinner parts would not decode closed).
    #[arg(long, value_name = "VOXELS")]
    watertight_offset: Option<f64>,
    /// Keep only the largest component of the converted surface (the paper's rule; by
    /// default every outer part is kept).
    #[arg(long)]
    largest_only: bool,
}

impl ConversionArgs {
    /// The library options these arguments describe, for tokens of the levels `levels`.
    pub fn options(&self, levels: &[u32]) -> anyhow::Result<WatertightOptions> {
        let base = WatertightOptions::for_levels(levels);
        let opts = WatertightOptions {
            res: self.watertight_res.unwrap_or(base.res),
            offset: self.watertight_offset.unwrap_or(base.offset),
            components: if self.largest_only { Components::Largest } else { Components::All },
        };
        opts.validate()?;
        Ok(opts)
    }
}

impl EncodeArgs {
    /// The library options these arguments describe; the sign mode is the library's default
    /// until [`EncodeArgs::choose_sign`] has seen the mesh.
    pub fn options(&self) -> anyhow::Result<EncodeOptions> {
        let preset = self.preset()?;
        let mut opts = EncodeOptions { preset: preset.clone(), ..EncodeOptions::default() };
        opts.pyramid.score = match self.score {
            ScoreArg::Error => Score::Error,
            ScoreArg::Paper => Score::Paper,
        };
        opts.pyramid.lambda_var = self.lambda_var;
        opts.pyramid.lambda_grad = self.lambda_grad;
        opts.pyramid.lambda_n = self.lambda_n;
        opts.pyramid.validate()?;
        if let Some(m) = self.margin {
            opts.margin = m;
        }
        if let Some(sign) = self.sign {
            opts.pivot.sign = sign.into();
        }
        if self.watertight {
            opts.watertight = Some(self.conversion.options(&preset.levels())?);
        }
        Ok(opts)
    }

    /// The preset of `--preset`, `--res`, `--levels` and `--ratios`.
    fn preset(&self) -> anyhow::Result<Preset> {
        let preset = match self.res {
            Some(res) => Preset::Pivot { res },
            None => self.preset.parse::<Preset>()?,
        };
        let budget = self.budget.as_deref().map(str::parse::<Budget>).transpose()?;
        let pyramid_levels = match &preset {
            Preset::Pyramid { levels, .. } | Preset::Budgeted { levels, .. } => {
                Some(levels.clone())
            }
            _ => None,
        };
        let preset = match (&self.levels, &self.ratios, budget, preset) {
            (None, None, None, p) => p,
            (levels, None, Some(budget), _) => match levels.clone().or(pyramid_levels) {
                Some(levels) => Preset::Budgeted { levels, budget },
                None => anyhow::bail!(
                    "--budget needs --levels or a pyramid --preset (e.g. pyramid-512)"
                ),
            },
            (_, Some(_), Some(_), _) => anyhow::bail!("give --ratios or --budget, not both"),
            (Some(levels), Some(ratios), None, _) => {
                Preset::Pyramid { levels: levels.clone(), ratios: ratios.clone() }
            }
            (Some(levels), None, None, Preset::Pyramid { ratios, .. })
                if ratios.len() == levels.len() =>
            {
                Preset::Pyramid { levels: levels.clone(), ratios }
            }
            (Some(levels), None, None, Preset::Budgeted { budget, .. }) => {
                Preset::Budgeted { levels: levels.clone(), budget }
            }
            (
                None,
                Some(ratios),
                None,
                Preset::Pyramid { levels, .. } | Preset::Budgeted { levels, .. },
            ) => Preset::Pyramid { levels, ratios: ratios.clone() },
            (Some(_), None, None, _) => {
                anyhow::bail!("--levels needs --ratios or --budget (or a pyramid --preset)")
            }
            (None, Some(_), None, _) => {
                anyhow::bail!("--ratios needs --levels or a pyramid --preset (e.g. pyramid-512)")
            }
        };
        preset.validate()?;
        Ok(preset)
    }

    /// Whether `--sign` was given.
    pub fn sign_given(&self) -> bool {
        self.sign.is_some()
    }

    /// The sign mode for a clean mesh (cleaning report `clean`) when `--sign` was not given
    /// ([`p2v_core::encode::policy::choose_sign`]); returns the one-line note to tell the user,
    /// if any.
    pub fn choose_sign(&self, clean: &CleanReport, opts: &mut EncodeOptions) -> Option<String> {
        if self.sign.is_some() {
            return None;
        }
        choose_sign(&clean.topology, opts).map(|choice| choice.to_string())
    }
}

/// Crack-closing rules, as named on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum Cracks {
    Label,
    FixSigns,
    Grow,
    Off,
}

/// How to decode.
#[derive(Debug, clap::Args)]
pub struct DecodeArgs {
    /// Decode grid resolution, a multiple of the tokens' levels (default: the tokens' finest).
    #[arg(long = "decode-res", value_name = "R")]
    decode_res: Option<u32>,
    /// Write the mesh in the normalized unit cube instead of the input's frame.
    #[arg(long)]
    normalized: bool,
    /// Average every plane at a vertex, as the paper does (default: prefer unmoved pivots).
    #[arg(long)]
    plain_average: bool,
    /// How to close cracks: label (inside/outside labels for the whole grid first: closed for
    /// every token set), fix-signs (local sign fixes, then growth: can leave holes), grow
    /// (extend planes into neighbouring cells, the SPEC prototype's rule), off (the paper's
    /// literal decoder, which leaves holes).
    #[arg(long, value_enum, default_value_t = Cracks::Label)]
    cracks: Cracks,
    /// With --cracks label: close holes up to 2 cells wide in the shell of tokens before
    /// labelling, so that they do not join its inside to the outside. For tokens a model
    /// predicted (the VAE's, a generative model's); the encoder's shells have no holes, and it
    /// would close gaps of 1–2 cells between their surfaces.
    #[arg(long)]
    close_holes: bool,
    /// Where to decode: auto (a hardware GPU if there is one, else the CPU), cpu, or gpu (any
    /// Vulkan adapter, lavapipe included). P2V_ADAPTER=NAME picks an adapter by name.
    #[arg(long, default_value = "auto", value_parser = ["auto", "cpu", "gpu"])]
    device: String,
}

impl DecodeArgs {
    /// The library options these arguments describe.
    pub fn options(&self) -> DecodeOptions {
        DecodeOptions {
            res: self.decode_res,
            normalized: self.normalized,
            field: FieldOptions {
                averaging: if self.plain_average {
                    Averaging::Plain
                } else {
                    Averaging::PreferUnmoved
                },
                cracks: match self.cracks {
                    Cracks::Label => CrackRule::Label,
                    Cracks::FixSigns => CrackRule::FixSigns,
                    Cracks::Grow => CrackRule::Grow,
                    Cracks::Off => CrackRule::Off,
                },
                close_holes: self.close_holes,
                ..FieldOptions::default()
            },
            ..DecodeOptions::default()
        }
    }
}

/// Opens the decoder `--device` asks for, as stage `device`; prints the notice of an `auto`
/// fallback to the CPU (unless `--quiet`).
pub fn open_decoder(
    args: &DecodeArgs,
    global: &Global,
    stages: &mut Stages<'_>,
) -> anyhow::Result<Decoder> {
    let choice: DeviceChoice = args.device.parse()?;
    let (decoder, notice) = stages.run("device", || Decoder::open(choice))?;
    if let Some(notice) = notice.filter(|_| !global.quiet) {
        eprintln!("{notice}");
    }
    Ok(decoder)
}

/// Fails unless `tokens` can be decoded with `opts`, before a device is opened.
pub fn check_decodable(tokens: &TokenSet, opts: &DecodeOptions) -> anyhow::Result<()> {
    tokens.validate()?;
    let grid = Grid::new(opts.res.unwrap_or(tokens.meta.r_max))?;
    p2v_core::decode::lift::check_levels(tokens, grid)?;
    Ok(())
}

/// How to measure (SPEC §6 defaults).
#[derive(Debug, clap::Args)]
pub struct MetricArgs {
    /// Surface samples per mesh (at most 10,000,000).
    #[arg(long, value_name = "N", default_value_t = MetricOptions::default().samples)]
    samples: usize,
    /// Points per side of the earth mover's distance (at most 16,384: its time grows with the
    /// square of the count).
    #[arg(long, value_name = "N", default_value_t = MetricOptions::default().emd_points)]
    emd_points: usize,
    /// Seed of the sampling.
    #[arg(long, default_value_t = MetricOptions::default().seed)]
    seed: u64,
}

impl MetricArgs {
    /// The library options these arguments describe.
    pub fn options(&self) -> anyhow::Result<MetricOptions> {
        let opts = MetricOptions {
            samples: self.samples,
            emd_points: self.emd_points,
            seed: self.seed,
            ..MetricOptions::default()
        };
        opts.validate()?;
        Ok(opts)
    }
}

/// Reads and cleans the mesh at `path`; what the reader tolerated is printed on stderr, one
/// `warning:` line each (also with `--quiet`: the input is not quite what it claims to be).
pub fn load_mesh(
    path: &Path,
    global: &Global,
    stages: &mut Stages<'_>,
) -> anyhow::Result<(TriMesh, CleanReport)> {
    let (raw, read) = stages
        .run("read", || io::read_mesh_with_report(path))
        .with_context(|| format!("cannot read {}", path.display()))?;
    print_warnings(path, &read);
    let cleaned = stages
        .run("clean", || raw.clean_with(&global.clean_options()))
        .with_context(|| format!("cannot use {}", path.display()))?;
    Ok(cleaned)
}

/// Prints each warning of `read` as one `warning: path: ...` line on stderr.
pub fn print_warnings(path: &Path, read: &io::ReadReport) {
    for warning in &read.warnings {
        eprintln!("warning: {}: {warning}", path.display());
    }
}

/// Fails unless `path` has an extension the mesh writer supports and a folder to go in
/// ([`check_output`]), before any work is done.
pub fn check_mesh_output(path: &Path) -> anyhow::Result<()> {
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("obj" | "ply" | "glb") => check_output(path),
        _ => anyhow::bail!(
            "cannot write {}: the output extension must be .obj, .ply or .glb",
            path.display()
        ),
    }
}

/// Fails unless a file can be made at `path` as far as its name tells
/// ([`io::check_output`]), before any work is done: a missing folder is found in a
/// millisecond rather than after the encode.
pub fn check_output(path: &Path) -> anyhow::Result<()> {
    io::check_output(path).with_context(|| format!("cannot write {}", path.display()))
}

/// Whether the outputs `a` and `b`, whose folders exist ([`check_output`]), are the same file:
/// through `..`, the current folder or links ([`io::link_target`]), whether or not the file
/// exists yet.
pub fn same_file(a: &Path, b: &Path) -> bool {
    let resolve = |p: &Path| {
        let p = io::link_target(p).ok()?;
        let dir = p.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
        Some(std::fs::canonicalize(dir).ok()?.join(p.file_name()?))
    };
    matches!((resolve(a), resolve(b)), (Some(x), Some(y)) if x == y)
}

/// Makes the output folder `path` (and its parents) before any work is done, so that a run of
/// minutes does not end on a file in its way.
pub fn create_output_folder(path: &Path) -> anyhow::Result<()> {
    io::create_folder(path).with_context(|| format!("cannot write into {}", path.display()))
}

/// Adds a mesh's size and topology to `report` under `key`.
pub fn report_mesh(report: &mut Report, key: &str, mesh: &TriMesh) {
    report.set(key, mesh_summary(mesh));
}

/// A mesh's size, topology and bounds, as [`report_mesh`] reports them. On a decoded mesh of
/// millions of triangles the topology takes a visible share of the run, so `decode` and
/// `roundtrip` time it as a stage.
pub fn mesh_summary(mesh: &TriMesh) -> serde_json::Value {
    mesh_report(mesh, Some(&mesh.topology()))
}

/// A mesh's size and bounds, and its topology when given: what [`mesh_summary`] reports, or
/// without the pass over every edge that the topology takes.
pub fn mesh_report(mesh: &TriMesh, topology: Option<&Topology>) -> serde_json::Value {
    let (lo, hi) = mesh.bounds();
    let mut report = serde_json::Map::new();
    report.insert("vertices".into(), mesh.positions.len().into());
    report.insert("triangles".into(), mesh.triangles.len().into());
    if let Some(topo) = topology {
        report.insert("watertight".into(), topo.is_watertight().into());
        report.insert("boundary_edges".into(), topo.boundary_edges.into());
        report.insert("non_manifold_edges".into(), topo.non_manifold_edges.into());
        report.insert("misoriented_edges".into(), topo.misoriented_edges.into());
        report.insert("components".into(), topo.components.into());
        report.insert("euler".into(), topo.euler.into());
    }
    report.insert("bounds_min".into(), lo.to_array().to_vec().into());
    report.insert("bounds_max".into(), hi.to_array().to_vec().into());
    report.into()
}
