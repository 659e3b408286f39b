//! `ddn sim …`: look at houses and what the agent sees.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use ddn_sim_bridge::{
    CameraConfig, EmbeddedSim, EpisodeStart, GeneratorConfig, House, HouseRef, HouseSplit, NavGrid,
    Pose, PreparedHouse, SimConfig, Simulator, generate_house, load_house,
};

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Write first-person RGB, depth and segmentation PNGs and a top-down map of a house.
    Render(RenderArgs),
    /// Print a house's rooms, objects and navigable area.
    Info {
        #[command(flatten)]
        house: HouseArg,
    },
    /// Generate many houses and report how many object types each holds (compare with
    /// ProcTHOR-10K: about 35-38 distinct types per house).
    Stats {
        /// Houses to generate (1..=100000).
        #[arg(long, default_value_t = 200, value_parser = clap::builder::RangedU64ValueParser::<u64>::new().range(1..=100_000))]
        houses: u64,
        /// Which split's seeds.
        #[arg(long, value_enum, default_value_t = SplitArg::Train)]
        split: SplitArg,
    },
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SplitArg {
    Train,
    Val,
    Test,
}

impl From<SplitArg> for HouseSplit {
    fn from(s: SplitArg) -> Self {
        match s {
            SplitArg::Train => HouseSplit::Train,
            SplitArg::Val => HouseSplit::Val,
            SplitArg::Test => HouseSplit::Test,
        }
    }
}

/// A generated house (a seed), a ProcTHOR house JSON file or one house of a JSON-lines
/// dataset file.
#[derive(Debug, Args)]
pub struct HouseArg {
    /// A house seed (generated; train seeds are 0-999999, val 1000000-1999999, test
    /// 2000000-2999999), a ProcTHOR house JSON file, or FILE#N: house N (0-based line) of a
    /// JSON-lines dataset file such as ProcTHOR-10K's train.jsonl.gz.
    #[arg(long, value_name = "SEED|FILE|FILE#N", value_parser = parse_house)]
    house: HouseSource,
}

/// Where `--house` comes from.
#[derive(Debug, Clone)]
enum HouseSource {
    Ref(HouseRef),
    Line(PathBuf, usize),
}

/// `--house`: a whole number is a generator seed, anything else must be an existing file,
/// optionally with `#N`.
fn parse_house(s: &str) -> Result<HouseSource, String> {
    if let Ok(seed) = s.parse::<u64>() {
        return Ok(HouseSource::Ref(HouseRef::Seed(seed)));
    }
    let path = Path::new(s);
    if path.is_file() {
        return Ok(HouseSource::Ref(HouseRef::File(path.to_owned())));
    }
    if let Some((file, n)) = s.rsplit_once('#')
        && let (true, Ok(n)) = (Path::new(file).is_file(), n.parse::<usize>())
    {
        return Ok(HouseSource::Line(file.into(), n));
    }
    Err(format!(
        "{:?} is neither a seed (a whole number), an existing ProcTHOR JSON file nor FILE#N (house N of an existing JSON-lines file)",
        ddn_dataset::io::shorten(s, 200)
    ))
}

/// The views `--views` may ask for: 360/N degrees must be a whole number of 30° turns.
const VIEWS: [u32; 6] = [1, 2, 3, 4, 6, 12];

fn parse_views(s: &str) -> Result<u32, String> {
    match s.parse::<u32>() {
        Ok(n) if VIEWS.contains(&n) => Ok(n),
        _ => Err(format!(
            "{s:?}: the views must split 360° into whole 30° turns, so N is one of 1, 2, 3, 4, 6, 12"
        )),
    }
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    #[command(flatten)]
    house: HouseArg,
    /// Output folder.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Image size in pixels (square, 16..=1024).
    #[arg(long, default_value_t = 300, value_parser = clap::builder::RangedU64ValueParser::<u32>::new().range(crate::eval_cmd::SIZES))]
    size: u32,
    /// Agent pose "x,z,yaw,horizon" in metres and degrees (default: the file's agent pose,
    /// or a free spot near the middle of the largest room).
    #[arg(long, value_name = "X,Z,YAW,HORIZON", value_parser = parse_pose)]
    pose: Option<Pose>,
    /// Render N views, turning right by 360/N degrees between them (N in 1, 2, 3, 4, 6, 12).
    #[arg(long, default_value_t = 4, value_parser = parse_views)]
    views: u32,
}

impl HouseArg {
    pub fn load(&self) -> Result<(House, Option<Pose>)> {
        let house = match &self.house {
            HouseSource::Ref(r) => r,
            HouseSource::Line(path, index) => {
                let mut lines = ddn_sim_bridge::load_house_lines(path, &[*index])
                    .with_context(|| format!("cannot load house {index} of {}", path.display()))?;
                let loaded = lines.remove(0).house;
                for w in &loaded.warnings {
                    note!("warning: {}", crate::shorten_line(&w.to_string()));
                }
                return Ok((loaded.house, loaded.agent));
            }
        };
        match house {
            HouseRef::Seed(seed) => {
                let h = generate_house(*seed, &GeneratorConfig::default())
                    .with_context(|| format!("cannot generate house {seed}"))?;
                Ok((h, None))
            }
            HouseRef::File(path) => {
                let loaded = load_house(path)
                    .with_context(|| format!("cannot load house {}", path.display()))?;
                // Once, plain: warnings go to stderr as text, not through the log.
                for w in &loaded.warnings {
                    note!("warning: {}", crate::shorten_line(&w.to_string()));
                }
                Ok((loaded.house, loaded.agent))
            }
            other => {
                bail!(
                    "{other}: the embedded simulator renders seeds and files (FILE#N for a house of a dataset file)"
                )
            }
        }
    }
}

fn parse_pose(s: &str) -> Result<Pose, String> {
    let bad = || {
        format!(
            "{:?}: expected four numbers x,z,yaw,horizon (metres, degrees)",
            ddn_dataset::io::shorten(s, 100)
        )
    };
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    if v.len() != 4 || v.iter().any(|x| !x.is_finite()) {
        return Err(bad());
    }
    Ok(Pose::from_metres(v[0], v[1], v[2], v[3]))
}

/// A free node near the middle of the largest room.
fn default_pose(house: &House, nav: &NavGrid) -> Option<Pose> {
    let room = house.rooms.iter().max_by(|a, b| {
        ddn_sim_bridge::geometry::polygon_area(&a.polygon)
            .abs()
            .total_cmp(&ddn_sim_bridge::geometry::polygon_area(&b.polygon).abs())
    })?;
    let n = room.polygon.len() as f32;
    let cx = room.polygon.iter().map(|p| p[0]).sum::<f32>() / n;
    let cz = room.polygon.iter().map(|p| p[1]).sum::<f32>() / n;
    let c = Pose::from_metres(cx, cz, 0.0, 0.0);
    // The nearest free node to the centre by straight-line distance.
    let (w, h, ox, oz) = nav.extent();
    let mut best: Option<(i64, Pose)> = None;
    for r in 0..h as i32 {
        for col in 0..w as i32 {
            let (ix, iz) = (ox + col, oz + r);
            if nav.is_free(ix, iz) {
                let dd = (ix - c.ix) as i64 * (ix - c.ix) as i64
                    + (iz - c.iz) as i64 * (iz - c.iz) as i64;
                if best.is_none_or(|(b, _)| dd < b) {
                    best = Some((
                        dd,
                        Pose {
                            ix,
                            iz,
                            yaw: 0,
                            horizon: 0,
                        },
                    ));
                }
            }
        }
    }
    best.map(|b| b.1)
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Render(args) => render(args),
        SimCommand::Info { house } => {
            let (house, agent) = house.load()?;
            let prepared =
                PreparedHouse::new(Arc::new(house)).context("the house cannot be simulated")?;
            let h = &prepared.house;
            out!(
                "house {}: {} rooms, {} walls, {} objects, {} distinct types",
                h.name,
                h.rooms.len(),
                h.walls.len(),
                h.objects.len(),
                h.object_types().len()
            );
            for (i, r) in h.rooms.iter().enumerate() {
                let area = ddn_sim_bridge::geometry::polygon_area(&r.polygon).abs();
                let n = h.objects.iter().filter(|o| o.room == Some(i)).count();
                out!(
                    "  {:<10} {:<10} {:>6.2} m²  {:>3} objects",
                    r.id,
                    r.room_type.name(),
                    area,
                    n
                );
            }
            out!(
                "  free lattice nodes: {} ({:.1} m² at 0.05 m)",
                prepared.nav.free_count(),
                prepared.nav.free_count() as f32 * 0.0025
            );
            if let Some(p) = agent.or_else(|| default_pose(h, &prepared.nav)) {
                let d = prepared.nav.distances_from(p.ix, p.iz);
                out!("  reachable from {p}: {} nodes", d.count());
            }
            out!(
                "  types: {}",
                h.object_types()
                    .iter()
                    .map(|t| t.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            Ok(())
        }
        SimCommand::Stats { houses, split } => {
            let split: HouseSplit = split.into();
            let cfg = GeneratorConfig::default();
            // ProcTHOR-10K's house index (house_idx_obj_*.json) never lists these 17 of the 109
            // types (structure and fixtures), so they are left out of the comparison.
            const UNLISTED: [&str; 17] = [
                "AluminumFoil",
                "Blinds",
                "Doorframe",
                "Doorway",
                "Faucet",
                "Footstool",
                "HandTowel",
                "HandTowelHolder",
                "LightSwitch",
                "ScrubBrush",
                "ShowerCurtain",
                "ShowerHead",
                "ToiletPaperHanger",
                "Towel",
                "TowelHolder",
                "WateringCan",
                "Window",
            ];
            let mut types = Vec::new();
            let mut all_types = Vec::new();
            let mut rooms = Vec::new();
            let mut objects = Vec::new();
            let t0 = std::time::Instant::now();
            for i in 0..houses {
                let h = generate_house(split.seed(i), &cfg)?;
                let t = h.object_types();
                all_types.push(t.len());
                types.push(t.iter().filter(|t| !UNLISTED.contains(&t.as_str())).count());
                rooms.push(h.rooms.len());
                objects.push(h.objects.len());
            }
            let secs = t0.elapsed().as_secs_f64();
            let mean = |v: &[usize]| v.iter().sum::<usize>() as f64 / v.len().max(1) as f64;
            let mut sorted = types.clone();
            sorted.sort();
            out!(
                "{houses} {split:?} houses in {secs:.2} s ({:.0} houses/s): rooms mean {:.2}; objects mean {:.1}; distinct types per house (all 109) mean {:.2}; of the 92 ProcTHOR-10K's index lists: mean {:.2}, median {}, min {}, max {}",
                houses as f64 / secs,
                mean(&rooms),
                mean(&objects),
                mean(&all_types),
                mean(&types),
                sorted.get(sorted.len() / 2).copied().unwrap_or(0),
                sorted.first().copied().unwrap_or(0),
                sorted.last().copied().unwrap_or(0)
            );
            out!(
                "ProcTHOR-10K (house_idx_obj_val.json, 1,000 houses): mean 35.75, median 38, min 4, max 70"
            );
            Ok(())
        }
    }
}

fn render(args: RenderArgs) -> Result<()> {
    let (house, agent) = args.house.load()?;
    let prepared = PreparedHouse::new(Arc::new(house)).context("the house cannot be simulated")?;
    let pose = match args.pose {
        Some(p) => p,
        None => agent
            .filter(|p| prepared.nav.admits(p))
            .or_else(|| default_pose(&prepared.house, &prepared.nav))
            .context("the house has no free floor for the agent")?,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let cam = CameraConfig::with_size(args.size, args.size);
    let name = prepared.house.name.clone();
    let mut sim = EmbeddedSim::new(
        SimConfig {
            camera: cam,
            render: true,
        },
        prepared.clone(),
    )?;
    sim.reset(&EpisodeStart {
        pose,
        // One turn per 30°, whatever the views: never the step limit.
        max_steps: u32::MAX,
    })
    .with_context(|| format!("pose {pose} is not free floor of {name}"))?;
    let views = args.views;
    let turns_per_view = 12 / views;
    let mut written = Vec::new();
    for v in 0..views {
        let frame = sim.render_now()?.clone();
        let p = sim.pose().context("no pose")?;
        let tag = format!("view{v}_yaw{}", p.yaw_deg());
        written.extend(crate::images::write_frame(&args.out, &tag, &frame)?);
        for _ in 0..turns_per_view {
            sim.step(ddn_sim_bridge::Action::RotateRight)?;
        }
    }
    let map = args.out.join("topdown.png");
    crate::images::top_down(&map, &prepared.house, &[pose], &[])?;
    written.push(map);
    for p in written {
        out!("wrote {}", p.display());
    }
    Ok(())
}
