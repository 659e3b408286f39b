//! Laws of the kinematics (proptest): collision symmetry, snapping, reachable floor.

use std::sync::{Arc, OnceLock};

use ddn_sim_bridge::action::{MOVE_DELTAS, YAWS, snap};
use ddn_sim_bridge::{
    Action, EmbeddedSim, GeneratorConfig, PreparedHouse, SimConfig, Simulator, generate_house,
};
use proptest::prelude::*;

fn houses() -> &'static Vec<PreparedHouse> {
    static H: OnceLock<Vec<PreparedHouse>> = OnceLock::new();
    H.get_or_init(|| {
        (0..4)
            .map(|s| {
                PreparedHouse::new(Arc::new(
                    generate_house(s * 7 + 1, &GeneratorConfig::default()).unwrap(),
                ))
                .unwrap()
            })
            .collect()
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, .. ProptestConfig::default() })]

    #[test]
    fn collision_is_symmetric_under_reversing_a_move(h in 0usize..4, fx in 0.0f64..1.0, fz in 0.0f64..1.0, yaw in 0u8..12) {
        let p = &houses()[h];
        let (w, hh, ox, oz) = p.nav.extent();
        let ix = ox + (fx * w as f64) as i32;
        let iz = oz + (fz * hh as f64) as i32;
        let (dx, dz) = MOVE_DELTAS[yaw as usize];
        let back = ((yaw as usize + YAWS / 2) % YAWS) as u8;
        prop_assert_eq!(p.nav.can_move(ix, iz, yaw), p.nav.can_move(ix + dx, iz + dz, back));
        if p.nav.can_move(ix, iz, yaw) {
            prop_assert!(p.nav.is_free(ix, iz) && p.nav.is_free(ix + dx, iz + dz));
        }
    }

    #[test]
    fn snapping_is_idempotent(x in -50.0f32..50.0) {
        let once = snap(x);
        prop_assert_eq!(snap(once as f32 * 0.05), once);
        prop_assert!((once as f32 * 0.05 - x).abs() <= 0.025 + 1e-4);
    }

    #[test]
    fn poses_reached_by_successful_moves_are_on_reachable_floor(h in 0usize..4, actions in prop::collection::vec(0usize..5, 1..150)) {
        let p = &houses()[h];
        let start = {
            let (w, hh, ox, oz) = p.nav.extent();
            let mut found = None;
            'o: for r in (0..hh as i32).rev() {
                for c in 0..w as i32 {
                    if p.nav.is_free(ox + c, oz + r) { found = Some((ox + c, oz + r)); break 'o; }
                }
            }
            found.unwrap()
        };
        let reach = p.nav.distances_from(start.0, start.1);
        let mut sim = EmbeddedSim::new(SimConfig { render: false, ..SimConfig::default() }, p.clone()).unwrap();
        let pose = ddn_sim_bridge::Pose { ix: start.0, iz: start.1, yaw: 0, horizon: 0 };
        sim.reset(&ddn_sim_bridge::EpisodeStart { pose, max_steps: 10_000 }).unwrap();
        for a in actions {
            let out = sim.step(Action::ALL[a]).unwrap();
            let q = out.observation.pose;
            prop_assert!(p.nav.is_free(q.ix, q.iz));
            prop_assert!(reach.moves(q.ix, q.iz).is_some());
        }
    }
}
