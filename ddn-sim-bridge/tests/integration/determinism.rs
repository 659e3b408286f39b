//! Same seed, same bits: houses, frames, episodes.

use std::sync::Arc;

use ddn_sim_bridge::{
    Action, EmbeddedSim, GeneratorConfig, HouseSplit, PreparedHouse, SimConfig, Simulator,
    conformance, generate_house,
};

fn fnv(bytes: impl Iterator<Item = u8>) -> u64 {
    let bytes: Vec<u8> = bytes.collect();
    ddn_dataset::hash::fnv1a(ddn_dataset::hash::FNV_OFFSET, &bytes)
}

#[test]
fn same_seed_same_house_same_frames() {
    let cfg = GeneratorConfig::default();
    for seed in [HouseSplit::Train.seed(11), HouseSplit::Test.seed(4)] {
        let a = Arc::new(generate_house(seed, &cfg).unwrap());
        let b = Arc::new(generate_house(seed, &cfg).unwrap());
        assert_eq!(a, b);
        assert_eq!(
            serde_json::to_string(&*a).unwrap(),
            serde_json::to_string(&*b).unwrap()
        );
        let start = conformance::a_start(&a).unwrap();
        let mut hashes = Vec::new();
        for house in [&a, &b] {
            let prepared = PreparedHouse::new(house.clone()).unwrap();
            let mut sim = EmbeddedSim::new(SimConfig::default(), prepared).unwrap();
            sim.reset(&start).unwrap();
            let mut h = Vec::new();
            for k in 0..20 {
                let act = [
                    Action::MoveAhead,
                    Action::RotateRight,
                    Action::LookDown,
                    Action::MoveAhead,
                    Action::LookUp,
                ][k % 5];
                let out = sim.step(act).unwrap();
                let f = out.observation.frame.unwrap();
                h.push((
                    fnv(f.rgb.iter().copied()),
                    fnv(f.depth.iter().flat_map(|d| d.to_le_bytes())),
                    fnv(f.ids.iter().flat_map(|d| d.to_le_bytes())),
                ));
            }
            hashes.push(h);
        }
        assert_eq!(hashes[0], hashes[1]);
    }
}

#[test]
fn different_seeds_differ() {
    let cfg = GeneratorConfig::default();
    let a = generate_house(1, &cfg).unwrap();
    let b = generate_house(2, &cfg).unwrap();
    assert_ne!(a, b);
}

/// The frames themselves are pinned: every trained module and figure in README.md was
/// measured on frames with exactly these bits, so a renderer change that moves a single
/// pixel (a faster rasteriser, a new culling rule) must show up here. If a change is meant
/// to alter the frames, the figures have to be measured again, and then these values change.
#[test]
fn frames_keep_their_bits() {
    use ddn_sim_bridge::{CameraConfig, Frame, Pose, Renderer};
    let house =
        Arc::new(generate_house(HouseSplit::Train.seed(0), &GeneratorConfig::default()).unwrap());
    let prepared = PreparedHouse::new(house.clone()).unwrap();
    let start = conformance::a_start(&house).unwrap().pose;
    let mut got = Vec::new();
    for size in [300u32, 128] {
        let cam = CameraConfig::with_size(size, size);
        let mut renderer = Renderer::new(cam).unwrap();
        let mut frame = Frame::new(&cam);
        let (mut rgb, mut depth, mut ids) = (Vec::new(), Vec::new(), Vec::new());
        for yaw in 0..12u8 {
            let pose = Pose {
                yaw,
                horizon: [-30i8, 0, 30, 60][yaw as usize % 4],
                ..start
            };
            renderer.render(&prepared.scene, &pose, &mut frame);
            rgb.extend_from_slice(&frame.rgb);
            depth.extend(frame.depth.iter().flat_map(|d| d.to_le_bytes()));
            ids.extend(frame.ids.iter().flat_map(|d| d.to_le_bytes()));
        }
        got.push(format!(
            "{size}: {:016x} {:016x} {:016x}",
            fnv(rgb.into_iter()),
            fnv(depth.into_iter()),
            fnv(ids.into_iter())
        ));
    }
    assert_eq!(
        got,
        [
            "300: a6d57bafc46e12c5 c8b79fe3d0c1b137 dc5edc7152aeeb3e",
            "128: cb7a59a577eef846 7da984f78f886ba7 ba1ab907500bcd1b"
        ],
        "the rendered frames changed"
    );
}
