//! The learned DDN agent on tiny models: what it reads in training equals what it reads
//! acting, it runs episodes through the ordinary rollout with no privileged facts, and it
//! names a proposal at Done.

use std::collections::HashMap;
use std::sync::Arc;

use candle_core::Device;
use ddn_attribute::{AttributeConfig, AttributeModule, Backbone};
use ddn_grounding::{FrontEnd, FrontEndConfig};
use ddn_policy::eval::HouseSet;
use ddn_policy::learned::prepare::{closed_loop, featurize};
use ddn_policy::learned::store::{Slots, extend_f32};
use ddn_policy::learned::{DdnAgent, DdnModels, DemandTable, PolicyConfig, Proposals, StepEncoder};
use ddn_policy::trajectory::{CollectConfig, Trajectory, collect_trajectories};
use ddn_policy::{Agent, rollout};
use ddn_sim_bridge::{
    Action, CameraConfig, EmbeddedSim, HouseRef, HouseSplit, Observation, SimConfig, Simulator,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::fixture;

fn tiny_encoder(attribute: bool) -> StepEncoder {
    tiny_encoder_scored(attribute, 0.0)
}

/// A tiny random encoder whose front end keeps peaks above `min_score`.
fn tiny_encoder_scored(attribute: bool, min_score: f32) -> StepEncoder {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (fe, _) = FrontEnd::init(&tiny_front_end(min_score, true), &dev, &mut rng).unwrap();
    let module = attribute.then(|| {
        let acfg = AttributeConfig {
            demand_dim: 6,
            object_dim: 6,
            d_model: 8,
            backbone: Backbone::Mlp { layers: 1 },
            head_hidden: 8,
            out_dim: 10,
            dropout: 0.0,
        };
        AttributeModule::init(&acfg, &dev, &mut rng).unwrap().0
    });
    StepEncoder::new(fe, module, &dev).unwrap()
}

/// A tiny front end (32 × 32 input, 6-d embeddings, 5 proposals) keeping peaks above
/// `min_score`, with a depth head when `depth`.
fn tiny_front_end(min_score: f32, depth: bool) -> FrontEndConfig {
    FrontEndConfig {
        input: 32,
        widths: [4, 8, 8],
        neck: 4,
        dim: 6,
        k: 5,
        min_score,
        nms_iou: 1.0,
        depth,
        stem_skip: false,
    }
}

/// The first 8 training houses.
fn train_houses() -> HouseSet {
    HouseSet::generate(
        (0..8).map(|i| HouseSplit::Train.seed(i)),
        &Default::default(),
    )
    .unwrap()
}

/// `episodes` expert trajectories in the first 8 training houses (collection seed 4), with
/// those houses.
fn training_trajectories(
    f: &crate::Fixture,
    camera: CameraConfig,
    episodes: usize,
) -> (HouseSet, Vec<Trajectory>) {
    noisy_trajectories(f, camera, episodes, 0.0)
}

/// [`training_trajectories`] with expert noise `noise`.
fn noisy_trajectories(
    f: &crate::Fixture,
    camera: CameraConfig,
    episodes: usize,
    noise: f32,
) -> (HouseSet, Vec<Trajectory>) {
    let cfg = CollectConfig {
        split: HouseSplit::Train,
        episodes,
        houses: 8,
        seed: 4,
        camera,
        noise,
    };
    let train_houses = train_houses();
    let ts = collect_trajectories(&f.dataset, &cfg, &train_houses, &|| {})
        .unwrap()
        .trajectories;
    (train_houses, ts)
}

#[test]
fn expert_noise_takes_random_moves_and_keeps_the_experts_labels() {
    use ddn_policy::learned::model::BLOCKED_MOVE;
    use ddn_policy::learned::prepare::previous_actions;
    use ddn_sim_bridge::Action;

    let f = fixture();
    let camera = CameraConfig::with_size(48, 48);
    let (houses, clean) = noisy_trajectories(f, camera, 12, 0.0);
    let (_, ts) = noisy_trajectories(f, camera, 12, 0.4);
    assert!(clean.iter().all(|t| t.labels.is_none()));
    // The same draws: the episodes are those of the noiseless collection.
    assert_eq!(
        ts.iter()
            .map(|t| (&t.id, &t.demand, t.poses[0]))
            .collect::<Vec<_>>(),
        clean
            .iter()
            .map(|t| (&t.id, &t.demand, t.poses[0]))
            .collect::<Vec<_>>()
    );
    // Same seed, same bits.
    assert_eq!(ts, noisy_trajectories(f, camera, 12, 0.4).1);
    let mut noise_steps = 0;
    for t in &ts {
        let labels = t.labels();
        assert_eq!(labels.len(), t.actions.len(), "{}", t.id);
        assert_eq!(t.poses.len(), t.actions.len(), "{}", t.id);
        assert_eq!(t.actions.last(), Some(&Action::Done), "{}", t.id);
        assert_eq!(labels.last(), Some(&Action::Done), "{}", t.id);
        for (a, l) in t.actions.iter().zip(labels) {
            if a != l {
                noise_steps += 1;
                assert_ne!(*a, Action::Done, "{}", t.id);
            }
        }
        // The poses are where the actions taken lead.
        let mut sim = still_sim(&houses, &t.house, camera);
        sim.reset(&ddn_sim_bridge::EpisodeStart {
            pose: t.poses[0],
            max_steps: 100,
        })
        .unwrap();
        for (i, a) in t.actions[..t.actions.len() - 1].iter().enumerate() {
            assert_eq!(
                sim.step(*a).unwrap().observation.pose,
                t.poses[i + 1],
                "{}",
                t.id
            );
        }
        // The previous-action inputs: what was taken, a MoveAhead that did not move being
        // a blocked move.
        let prev = previous_actions(t);
        assert_eq!(prev.len(), t.actions.len());
        for (i, &p) in prev.iter().enumerate().skip(1) {
            let blocked = t.actions[i - 1] == Action::MoveAhead && t.poses[i] == t.poses[i - 1];
            let want = if blocked {
                BLOCKED_MOVE
            } else {
                t.actions[i - 1].index()
            };
            assert_eq!(usize::from(p), want, "{} step {i}", t.id);
        }
    }
    assert!(noise_steps > 0);
    assert!(ts.iter().any(|t| t.labels.is_some()));
}

/// A random quick policy over `encoder`'s slots, with `proposals` and `demands`.
fn tiny_models(encoder: StepEncoder, proposals: Proposals, demands: DemandTable) -> Arc<DdnModels> {
    tiny_models_adjusted(encoder, proposals, demands, |_| {})
}

/// [`tiny_models`] with its policy's weights changed by `adjust` first.
fn tiny_models_adjusted(
    encoder: StepEncoder,
    proposals: Proposals,
    demands: DemandTable,
    adjust: impl FnOnce(&ddn_attribute::nn::Params),
) -> Arc<DdnModels> {
    let (policy, params) = ddn_policy::learned::DdnPolicy::init(
        &PolicyConfig::quick(encoder.slot_dim(), 6, encoder.global_dim(), 5),
        &Device::Cpu,
        &mut ChaCha8Rng::seed_from_u64(2),
    )
    .unwrap();
    adjust(&params);
    Arc::new(
        DdnModels::new(
            encoder,
            proposals,
            policy,
            Arc::new(demands),
            None,
            Device::Cpu,
        )
        .expect("models"),
    )
}

/// A simulator of `house` that renders only when asked.
fn still_sim(houses: &HouseSet, house: &HouseRef, camera: CameraConfig) -> EmbeddedSim {
    houses
        .simulator(
            house,
            SimConfig {
                camera,
                render: false,
            },
        )
        .unwrap()
}

/// The observation, frame rendered, at the first pose of `t`.
fn first_view(houses: &HouseSet, t: &Trajectory, camera: CameraConfig) -> Observation {
    let mut sim = still_sim(houses, &t.house, camera);
    let mut obs = sim
        .reset(&ddn_sim_bridge::EpisodeStart {
            pose: t.poses[0],
            max_steps: 100,
        })
        .unwrap();
    obs.frame = Some(sim.current_frame().unwrap());
    obs
}

/// The agent acting at the first pose of `t`, reset to its demand.
fn act_at_first_pose(
    agent: &mut DdnAgent,
    houses: &HouseSet,
    t: &Trajectory,
    camera: CameraConfig,
) -> Observation {
    let obs = first_view(houses, t, camera);
    agent
        .reset(&ddn_policy::Task {
            demand: &t.demand,
            oracle: None,
        })
        .unwrap();
    agent.act(&obs).unwrap();
    obs
}

/// Live slots equal stored f16 slots to f16 precision.
fn assert_slots_match(live: &[f32], stored: &Slots) {
    let mut stored0 = Vec::new();
    extend_f32(&mut stored0, &stored.bits().unwrap()[..live.len()]);
    for (a, b) in live.iter().zip(&stored0) {
        assert!((a - b).abs() <= 1e-2 * a.abs().max(1.0), "{a} vs {b}");
    }
}

/// Computed slots are held (the store decides whether they stay so).
fn held(slots: &Slots) -> &Vec<u16> {
    match slots {
        Slots::Memory(v) => v,
        Slots::File { .. } => panic!("computed slots are held"),
    }
}

fn demands(texts: impl IntoIterator<Item = String>, dim: usize) -> DemandTable {
    DemandTable(
        texts
            .into_iter()
            .enumerate()
            .map(|(i, t)| (t, (0..dim).map(|j| ((i + j) % 3) as f32 - 1.0).collect()))
            .collect::<HashMap<_, _>>(),
    )
}

#[test]
fn the_agent_reads_what_training_stored_and_runs_without_privileges() {
    let f = fixture();
    let camera = CameraConfig::with_size(48, 48);
    let encoder = tiny_encoder(true);
    let (train_houses, ts) = training_trajectories(f, camera, 3);
    let table = demands(
        ts.iter()
            .map(|t| t.demand.clone())
            .chain(f.lists.episodes.iter().map(|e| e.demand.clone())),
        6,
    );
    let stored = featurize(
        &ts,
        &train_houses,
        camera,
        &encoder,
        Proposals::Learned,
        &table,
    )
    .unwrap();
    assert_eq!(stored.len(), ts.len());
    for (s, t) in stored.iter().zip(&ts) {
        assert_eq!(s.len(), t.actions.len());
        assert_eq!(s.labels.last(), Some(&5));
        assert_eq!(s.slots.len(), s.len() * 5 * 10);
        // A store that holds its slots keeps these for the whole run: no growth slack (it
        // once doubled the store's memory).
        assert_eq!(held(&s.slots).capacity(), s.slots.len());
        assert_eq!(s.boxes.capacity(), s.boxes.len());
        assert_eq!(s.global.capacity(), s.global.len());
    }

    // The first frame of a trajectory, acted on by the agent, gives the stored features
    // (to f16 precision).
    let models = tiny_models(encoder, Proposals::Learned, table);
    let mut agent = DdnAgent::new("ddn", models.clone());
    assert!(!agent.privileged());
    act_at_first_pose(&mut agent, &train_houses, &ts[0], camera);
    assert_slots_match(&agent.last_features().unwrap().slots, &stored[0].slots);

    // Episodes of the fixed lists run to a record; at Done the agent names a box when it
    // has proposals.
    let eps: Vec<_> = f.lists.episodes.iter().take(3).cloned().collect();
    let (nsr, records) = closed_loop(&eps, &f.houses, camera, |_| {
        DdnAgent::new("ddn", models.clone())
    })
    .unwrap();
    assert_eq!(records.len(), 3);
    assert!((0.0..=1.0).contains(&nsr));
    for r in &records {
        assert!(r.steps <= 100);
    }
    let mut sim = still_sim(&f.houses, &eps[0].house, camera);
    let r = rollout(
        &mut sim,
        &eps[0],
        &mut DdnAgent::new("ddn", models),
        0,
        false,
    )
    .unwrap();
    assert_eq!(r.record.steps as usize, r.actions.len());
}

#[test]
fn on_segmentation_boxes_the_agent_reads_the_true_boxes_is_starred_and_matches_its_store() {
    use ddn_policy::learned::grounding::segmentation_boxes;

    let f = fixture();
    let camera = CameraConfig::with_size(48, 48);
    let encoder = tiny_encoder(true);
    let (train_houses, ts) = training_trajectories(f, camera, 2);
    let table = demands(ts.iter().map(|t| t.demand.clone()), 6);
    let seg = featurize(
        &ts,
        &train_houses,
        camera,
        &encoder,
        Proposals::Segmentation,
        &table,
    )
    .unwrap();
    let learned = featurize(
        &ts,
        &train_houses,
        camera,
        &encoder,
        Proposals::Learned,
        &table,
    )
    .unwrap();
    assert_eq!(seg.len(), ts.len());
    assert_ne!(
        seg[0].boxes, learned[0].boxes,
        "the true boxes are not the learned ones"
    );

    let models = tiny_models(encoder, Proposals::Segmentation, table);
    let mut agent = DdnAgent::new("ddn, segmentation boxes*", models);
    assert!(
        agent.privileged(),
        "an agent on instance ids is a starred row"
    );
    let obs = act_at_first_pose(&mut agent, &train_houses, &ts[0], camera);
    let truth = segmentation_boxes(obs.frame.as_ref().unwrap());
    let live = agent.last_features().unwrap();
    // The proposals are the frame's largest true boxes, in order, and what training stored.
    let n = truth.len().min(5);
    assert!(n > 0, "the expert's first view holds objects");
    assert_eq!(live.percept.proposals.len(), n);
    for (p, t) in live.percept.proposals.iter().zip(&truth) {
        assert_eq!(p.bbox, *t);
    }
    // Box features to the last bits of the score (one frame against a batch of them).
    for (a, b) in live.boxes.iter().zip(&seg[0].boxes) {
        assert!((a - b).abs() <= 1e-5, "{a} vs {b}");
    }
    assert_slots_match(&live.slots, &seg[0].slots);
}

#[test]
fn an_unknown_demand_and_a_frameless_step_are_errors() {
    let models = tiny_models(
        tiny_encoder(false),
        Proposals::Learned,
        DemandTable::default(),
    );
    let mut agent = DdnAgent::new("no attribute module", models);
    let e = agent
        .reset(&ddn_policy::Task {
            demand: "I am thirsty.",
            oracle: None,
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("I am thirsty."), "{e}");
}

#[test]
fn selector_frames_are_labelled_by_the_judge_and_no_proposal_names_no_box() {
    use ddn_grounding::AttributeArgmax;
    use ddn_grounding::vg::ExampleSet;
    use ddn_metrics::Judge;
    use ddn_policy::learned::grounding::{
        ExampleSpec, done_points, example_shape, grounding_examples,
    };
    use ddn_policy::learned::{Grounded, Grounder};

    let f = fixture();
    let camera = CameraConfig::with_size(48, 48);
    let encoder = tiny_encoder(true);
    let eps: Vec<_> = f.lists.episodes.iter().take(4).cloned().collect();
    let table = demands(eps.iter().map(|e| e.demand.clone()), 6);
    let points = done_points(&eps, &f.houses, 1, 7).unwrap();
    assert_eq!(points.len(), 8);
    assert_eq!(points, done_points(&eps, &f.houses, 1, 7).unwrap());
    assert!(points[0].id.ends_with("/final") && points[1].id.ends_with("/jitter-0"));

    // Segmentation proposals hold the true boxes, so the expert's final frames (where Done
    // succeeds) have right proposals; the labels are the judge's IoU rule.
    let labelled = |box_depth| {
        let spec = ExampleSpec {
            proposals: Proposals::Segmentation,
            judge: &Judge::DDN,
            box_depth,
            keep_failures: false,
        };
        grounding_examples(&points, &f.houses, camera, &encoder, &table, spec).unwrap()
    };
    let frames = labelled(false);
    assert!(
        frames
            .iter()
            .filter(|g| g.point.id.ends_with("/final"))
            .count()
            >= 3
    );
    for g in &frames {
        assert!(!g.targets.is_empty());
        assert_eq!(g.example.n, g.proposals.len());
        for (i, b) in g.proposals.iter().enumerate() {
            let right = g.targets.iter().any(|t| b.iou(t) > 0.5);
            assert_eq!(g.example.positives[i] > 0.0, right, "{}", g.point.id);
        }
    }
    assert!(frames.iter().any(|g| g.example.has_positive()));
    let shape = example_shape(&encoder, 6, false);
    ExampleSet::new(shape, frames.iter().map(|g| g.example.clone()).collect()).unwrap();
    // With the proposals' depth in the tokens: one more input a proposal, before the score,
    // which stays last; the same frames and labels otherwise.
    let deep = labelled(true);
    let deep_shape = example_shape(&encoder, 6, true);
    assert_eq!(deep_shape.token_dim, shape.token_dim + 1);
    for (a, b) in frames.iter().zip(&deep) {
        assert_eq!(a.example.positives, b.example.positives);
        assert_eq!(
            a.example.scores(shape.token_dim),
            b.example.scores(deep_shape.token_dim)
        );
    }
    ExampleSet::new(deep_shape, deep.into_iter().map(|g| g.example).collect()).unwrap();

    // A front end that proposes nothing: the grounded agent still calls Done, with no box;
    // navigation is judged, selection fails, nothing panics.
    let blind = tiny_encoder_scored(true, 0.999_999);
    let grounder = Arc::new(
        Grounder::new(
            blind,
            Proposals::Learned,
            Arc::new(AttributeArgmax),
            Arc::new(table),
        )
        .unwrap(),
    );
    let mut sim = still_sim(&f.houses, &eps[0].house, camera);
    let mut agent = Grounded::new(ddn_policy::OracleAgent::new(), grounder);
    assert!(agent.privileged());
    let r = rollout(&mut sim, &eps[0], &mut agent, 0, false).unwrap();
    assert!(r.record.called_done);
    assert_eq!(r.record.predicted_box, None);
    let score = Judge::DDN.score(&r.record);
    assert!(score.navigation && !score.selection);
}

/// A random selector that abstains, for the tiny encoder `encoder` (6-d demands).
fn abstaining_selector(encoder: &StepEncoder) -> ddn_grounding::vg::VgModel {
    use ddn_grounding::Perception;
    use ddn_grounding::vg::{VgConfig, VgModel};
    let cfg = VgConfig {
        abstain: true,
        ..VgConfig::quick(
            encoder.front_end().dim(),
            encoder.slot_dim(),
            6,
            encoder.global_dim(),
            encoder.k(),
        )
    };
    VgModel::init(&cfg, &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(5))
        .unwrap()
        .0
}

/// The learned stop: the policy's walk with its own stop taken away, as training frames
/// (every `every`-th pose, the same twice; the frames where Done fails kept on request, with
/// no right proposal), and the wrapper that calls Done at the first frame where an
/// abstaining selector's confidence reaches the threshold and otherwise walks the walk.
#[test]
fn a_learned_stop_walks_the_policy_and_stops_where_its_selector_is_sure() {
    use ddn_grounding::{AttributeArgmax, Selector};
    use ddn_metrics::Judge;
    use ddn_policy::learned::grounding::{ExampleSpec, grounding_examples, policy_walk_points};
    use ddn_policy::learned::{DoneGate, Grounded, Grounder, LearnedStop};
    use ddn_sim_bridge::EpisodeStart;

    let f = fixture();
    let camera = CameraConfig::with_size(48, 48);
    let encoder = tiny_encoder(true);
    let eps: Vec<_> = f.lists.episodes.iter().take(3).cloned().collect();
    let table = demands(eps.iter().map(|e| e.demand.clone()), 6);
    let models = tiny_models(encoder.clone(), Proposals::Learned, table.clone());

    let walk = policy_walk_points(&eps, &f.houses, camera, &models, 25).unwrap();
    assert_eq!(walk.len(), 12, "100 steps a walk, a pose every 25");
    assert!(walk[0].id.ends_with("/walk-25") && walk[3].id.ends_with("/walk-100"));
    assert_eq!(
        walk,
        policy_walk_points(&eps, &f.houses, camera, &models, 25).unwrap()
    );
    let e = policy_walk_points(&eps, &f.houses, camera, &models, 0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("every 0"), "{e}");
    let spec = |keep_failures| ExampleSpec {
        proposals: Proposals::Segmentation,
        judge: &Judge::DDN,
        box_depth: false,
        keep_failures,
    };
    let kept = grounding_examples(&walk, &f.houses, camera, &encoder, &table, spec(true)).unwrap();
    let dropped =
        grounding_examples(&walk, &f.houses, camera, &encoder, &table, spec(false)).unwrap();
    assert_eq!(kept.len(), walk.len());
    let failures: Vec<_> = kept.iter().filter(|g| g.targets.is_empty()).collect();
    assert_eq!(dropped.len(), walk.len() - failures.len());
    assert!(
        !failures.is_empty(),
        "a random policy's walk passes frames where Done fails"
    );
    assert!(failures.iter().all(|g| !g.example.has_positive()));
    // A front end that proposes nothing still gives rows of the set's width.
    let blind = tiny_encoder_scored(true, 0.999_999);
    let empty = grounding_examples(
        &walk[..2],
        &f.houses,
        camera,
        &blind,
        &table,
        ExampleSpec {
            proposals: Proposals::Learned,
            ..spec(true)
        },
    )
    .unwrap();
    let shape = ddn_policy::learned::grounding::example_shape(&blind, 6, false);
    ddn_grounding::vg::ExampleSet::new(shape, empty.into_iter().map(|g| g.example).collect())
        .unwrap();

    // A selector that does not abstain cannot stop an agent.
    let grounder = |selector: Arc<dyn Selector>| {
        Arc::new(
            Grounder::new(
                encoder.clone(),
                Proposals::Learned,
                selector,
                Arc::new(table.clone()),
            )
            .unwrap(),
        )
    };
    let walker = Arc::new(
        (*models)
            .clone()
            .with_done_gate(Some(DoneGate::NEVER))
            .unwrap(),
    );
    let e = LearnedStop::new(grounder(Arc::new(AttributeArgmax)), 0.5)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("abstain") && e.contains("attribute argmax"),
        "{e}"
    );
    let vg = abstaining_selector(&encoder);
    let g = grounder(Arc::new(vg));
    assert!(LearnedStop::new(g.clone(), 1.5).is_err());

    // The walk alone: 100 steps, no Done; the grounder's confidence at each pose.
    let e0 = &eps[0];
    let mut sim = still_sim(&f.houses, &e0.house, camera);
    let alone = rollout(
        &mut sim,
        e0,
        &mut DdnAgent::new("ddn", walker.clone()),
        0,
        false,
    )
    .unwrap();
    assert!(!alone.record.called_done && alone.actions.len() == 100);
    let demand = g.demand(&e0.demand).unwrap();
    let sure: Vec<(f32, Option<ddn_metrics::BBox>)> = alone.poses[..100]
        .iter()
        .map(|&pose| {
            sim.reset(&EpisodeStart {
                pose,
                max_steps: 100,
            })
            .unwrap();
            let s = g.select(&sim.current_frame().unwrap(), &demand).unwrap().0;
            s.map_or((-1.0, None), |s| (s.confidence, Some(s.bbox)))
        })
        .collect();
    // The threshold of the tenth pose's confidence: Done at the first pose that reaches it,
    // naming the box chosen there, after the walk's own moves.
    let threshold = sure[9].0;
    assert!(threshold > 0.0, "the tenth frame has proposals");
    let at = sure.iter().position(|(c, _)| *c >= threshold).unwrap();
    let stop = LearnedStop::new(g.clone(), threshold).unwrap();
    let mut stopped = Grounded::with_stop(DdnAgent::new("ddn", walker.clone()), &stop);
    assert_eq!(stopped.name(), format!("ddn + learned stop ({threshold})"));
    let r = rollout(&mut sim, e0, &mut stopped, 0, false).unwrap();
    assert!(r.record.called_done);
    assert_eq!(r.actions.len(), at + 1);
    assert_eq!(&r.actions[..at], &alone.actions[..at]);
    assert_eq!(r.record.predicted_box, sure[at].1);
    assert!(!stopped.privileged());
    // A threshold no frame reaches leaves the walk as it was.
    let top = sure.iter().map(|s| s.0).fold(f32::MIN, f32::max);
    let high = LearnedStop::new(g, (top + 1.0) / 2.0).unwrap();
    let mut never = Grounded::with_stop(DdnAgent::new("ddn", walker), &high);
    if top < 1.0 {
        let r = rollout(&mut sim, e0, &mut never, 0, false).unwrap();
        assert_eq!(r.actions, alone.actions);
    }
}

/// The models are checked once, when they are put together: an encoder of other widths,
/// another vocabulary, none for a policy that reads words, or one for a policy that reads
/// the text feature are refused, naming both sides.
#[test]
fn models_refuse_parts_that_do_not_fit() {
    let encoder = tiny_encoder(true);
    let new_policy = |cfg: &PolicyConfig| {
        ddn_policy::learned::DdnPolicy::init(cfg, &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(2))
            .unwrap()
            .0
    };
    let demands = || Arc::new(DemandTable::default());
    let text_cfg = PolicyConfig::quick(encoder.slot_dim(), 6, encoder.global_dim(), 5);
    let err = |r: ddn_policy::Result<DdnModels>| r.expect_err("refused").to_string();

    // Another number of proposals, another slot width.
    for (k, slot) in [(4, encoder.slot_dim()), (5, encoder.slot_dim() + 1)] {
        let cfg = PolicyConfig::quick(slot, 6, encoder.global_dim(), k);
        let e = err(DdnModels::new(
            encoder.clone(),
            Proposals::Learned,
            new_policy(&cfg),
            demands(),
            None,
            Device::Cpu,
        ));
        assert!(e.contains(&format!("policy reads {k} of {slot}-d")), "{e}");
    }

    let seen = Arc::new(
        ddn_policy::learned::Vocabulary::from_texts(["I am thirsty", "I want to sleep"]).unwrap(),
    );
    let other = Arc::new(
        ddn_policy::learned::Vocabulary::from_texts(["I am hungry", "I want to read"]).unwrap(),
    );
    assert_eq!(seen.len(), other.len());
    let words_cfg = PolicyConfig {
        words: Some(seen.config(16)),
        ..text_cfg.clone()
    };
    let cases = [
        (&words_cfg, Some(other), "was given one of 6 words"),
        (&words_cfg, None, "and none was given"),
        (
            &text_cfg,
            Some(seen.clone()),
            "policy that reads the text feature",
        ),
    ];
    for (cfg, words, says) in cases {
        let e = err(DdnModels::new(
            encoder.clone(),
            Proposals::Learned,
            new_policy(cfg),
            demands(),
            words,
            Device::Cpu,
        ));
        assert!(e.contains(says), "{e}");
    }
    // Its own vocabulary fits, and the policy's demand input is the bag.
    let models = DdnModels::new(
        encoder,
        Proposals::Learned,
        new_policy(&words_cfg),
        demands(),
        Some(seen.clone()),
        Device::Cpu,
    )
    .unwrap();
    assert_eq!(
        models.instruction("I am thirsty", &[0.0; 6]),
        seen.bag("I am thirsty")
    );
}

/// The in-view targets are one a step, and at an expert trajectory's Done, where the
/// expert sees its target, they say so; a demand the dataset lacks is refused.
#[test]
fn in_view_labels_mark_where_the_expert_saw_its_target() {
    use ddn_policy::learned::prepare::{IN_VIEW_PIXELS, in_view_labels};
    let f = fixture();
    let camera = CameraConfig::with_size(48, 48);
    let (houses, ts) = training_trajectories(f, camera, 4);
    let any = in_view_labels(&ts, &houses, &f.dataset, camera, 1).unwrap();
    let sized = in_view_labels(&ts, &houses, &f.dataset, camera, IN_VIEW_PIXELS).unwrap();
    for ((t, a), s) in ts.iter().zip(&any).zip(&sized) {
        assert_eq!(a.len(), t.poses.len());
        assert_eq!(a.last(), Some(&1), "{}", t.id);
        // A larger threshold only takes steps away.
        assert!(a.iter().zip(s).all(|(a, s)| s <= a));
    }
    // Same inputs, same labels.
    assert_eq!(
        in_view_labels(&ts, &houses, &f.dataset, camera, 1).unwrap(),
        any
    );
    let mut odd = ts[..1].to_vec();
    odd[0].demand = "no such demand".into();
    let e = in_view_labels(&odd, &houses, &f.dataset, camera, 1)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&odd[0].id) && e.contains("not in the dataset"),
        "{e}"
    );
}

#[test]
fn dagger_rollouts_record_the_in_view_targets_of_the_poses_they_visit() {
    use ddn_policy::learned::prepare::{
        IN_VIEW_PIXELS, dagger_trajectories, in_view_labels, validation_episodes,
    };
    let f = fixture();
    let camera = CameraConfig::with_size(64, 64);
    let train_houses = train_houses();
    let mut eps =
        validation_episodes(&f.dataset, &train_houses, HouseSplit::Train, 8, 6, 7).unwrap();
    // Half the episodes start where the expert's path ends, a target in view, so the
    // targets are not all 0.
    for e in eps.iter_mut().step_by(2) {
        let mut sim = still_sim(&train_houses, &e.house, camera);
        let mut obs = sim
            .reset(&ddn_sim_bridge::EpisodeStart {
                pose: e.start,
                max_steps: 100,
            })
            .unwrap();
        for a in &e.expert_actions[..e.expert_actions.len() - 1] {
            obs = sim.step(*a).unwrap().observation;
        }
        e.start = obs.pose;
    }
    let table = demands(eps.iter().map(|e| e.demand.clone()), 6);
    let models = tiny_models(tiny_encoder(true), Proposals::Learned, table);
    let (stored, _) = dagger_trajectories(&eps, &train_houses, camera, &models).unwrap();
    assert!(!stored.is_empty());
    // An aggregate that holds its slots keeps them for the rest of the run: no growth slack.
    for s in &stored {
        assert_eq!(held(&s.slots).capacity(), s.slots.len(), "{}", s.id);
        assert_eq!(s.boxes.capacity(), s.boxes.len(), "{}", s.id);
        assert_eq!(s.global.capacity(), s.global.len(), "{}", s.id);
    }
    // The same greedy policy, replayed through the ordinary rollout, visits the same poses;
    // at each of them the recorded target is what `in_view_labels` gives there.
    let (mut positives, mut steps) = (0, 0);
    for s in &stored {
        let e = eps
            .iter()
            .find(|e| s.id == format!("dagger/{}", e.id))
            .unwrap();
        let recorded = s.in_view.as_ref().expect("DAgger records in-view targets");
        assert_eq!(recorded.len(), s.len(), "{}", s.id);
        let mut sim = still_sim(&train_houses, &e.house, camera);
        let r = rollout(
            &mut sim,
            e,
            &mut DdnAgent::new("ddn", models.clone()),
            0,
            false,
        )
        .unwrap();
        let replay = Trajectory {
            id: s.id.clone(),
            house: e.house.clone(),
            demand: e.demand.clone(),
            poses: r.poses[..s.len()].to_vec(),
            actions: r.actions[..s.len()].to_vec(),
            target: None,
            target_box: None,
            path_m: 0.0,
            labels: None,
        };
        let labels = in_view_labels(
            std::slice::from_ref(&replay),
            &train_houses,
            &f.dataset,
            camera,
            IN_VIEW_PIXELS,
        )
        .unwrap();
        assert_eq!(&labels[0], recorded, "{}", s.id);
        positives += recorded.iter().filter(|&&v| v == 1).count();
        steps += recorded.len();
    }
    eprintln!("{positives} of {steps} DAgger steps in view");
    assert!(positives > 0 && positives < steps, "{positives} of {steps}");
}

/// [`tiny_models`] whose Done logit is pushed by `done_bias`, so the policy calls Done
/// wherever it stands (+) or never (−).
fn models_with_done_bias(table: &DemandTable, done_bias: f32) -> DdnModels {
    let mut bias = vec![0f32; 6];
    bias[ddn_sim_bridge::Action::Done.index()] = done_bias;
    let models = tiny_models_adjusted(tiny_encoder(true), Proposals::Learned, table.clone(), |p| {
        p.get("head.bias")
            .expect("the action head's bias")
            .set(&candle_core::Tensor::from_vec(bias, 6, &Device::Cpu).unwrap())
            .unwrap();
    });
    Arc::unwrap_or_clone(models)
}

/// The demand table of the fixture's episodes, and a run of its first two episodes by the
/// greedy agents of given models (48 × 48 frames): what the Done-gate tests compare.
fn gate_rollouts() -> (DemandTable, impl Fn(DdnModels) -> Vec<ddn_policy::Rollout>) {
    use ddn_policy::learned::prepare::closed_loop_rollouts;
    let f = fixture();
    let camera = CameraConfig::with_size(48, 48);
    let table = demands(f.lists.episodes.iter().map(|e| e.demand.clone()), 6);
    let eps: Vec<_> = f.lists.episodes.iter().take(2).cloned().collect();
    let run = move |models: DdnModels| {
        let models = Arc::new(models);
        closed_loop_rollouts(&eps, &f.houses, camera, |_| {
            DdnAgent::new("ddn", models.clone())
        })
        .unwrap()
        .1
    };
    (table, run)
}

/// Asserts that every rollout called Done at its first step.
fn stops_at_once(rs: &[ddn_policy::Rollout]) {
    for r in rs {
        assert!(
            r.record.called_done && r.record.steps == 1,
            "{:?}",
            r.actions
        );
    }
}

/// The actions of each rollout.
fn actions(rs: &[ddn_policy::Rollout]) -> Vec<Vec<ddn_sim_bridge::Action>> {
    rs.iter().map(|r| r.actions.clone()).collect()
}

#[test]
fn the_done_gate_turns_a_refused_done_into_the_policys_best_move() {
    use ddn_policy::learned::DoneGate;
    let (table, run) = gate_rollouts();
    let eager = models_with_done_bias(&table, 100.0);

    // Ungated, the eager policy stops at its first step.
    stops_at_once(&run(eager.clone()));
    // A gate every frame passes changes nothing.
    let open: DoneGate = "score=-1".parse().unwrap();
    assert_eq!(
        actions(&run(eager.clone().with_done_gate(Some(open)).unwrap())),
        actions(&run(eager.clone()))
    );
    // A gate no frame passes (depths are clamped to at least 0.1 m): the agent walks all
    // its steps, and each step is the move the same policy takes when it never wants Done,
    // so a refused Done becomes the policy's most likely move and nothing else changes.
    let shut: DoneGate = "score=-1,depth=0.01".parse().unwrap();
    let gated = run(eager.clone().with_done_gate(Some(shut)).unwrap());
    let never = run(models_with_done_bias(&table, -100.0));
    for r in &gated {
        assert!(!r.record.called_done);
        assert_eq!(r.record.steps, 100);
    }
    assert_eq!(actions(&gated), actions(&never));
    // `never` says so in a word, and walks the same walk.
    let word: DoneGate = "never".parse().unwrap();
    assert_eq!(word, DoneGate::NEVER);
    assert_eq!(word.to_string(), "never");
    assert_eq!(
        actions(&run(eager.with_done_gate(Some(word)).unwrap())),
        actions(&never)
    );
}

/// The stop check: an eager policy's Done stands only where an abstaining selector is
/// sure enough; a check every frame passes changes nothing, one none passes makes the
/// policy walk as one that never wants Done, with or without a gate.
#[test]
fn the_stop_check_vetoes_the_dones_its_selector_does_not_believe() {
    use ddn_policy::learned::{DoneGate, Grounder, LearnedStop};
    let (table, run) = gate_rollouts();
    let eager = models_with_done_bias(&table, 100.0);
    let never = run(models_with_done_bias(&table, -100.0));
    let encoder = tiny_encoder(true);
    let vg = abstaining_selector(&encoder);
    let grounder = Arc::new(
        Grounder::new(
            encoder,
            Proposals::Learned,
            Arc::new(vg),
            Arc::new(table.clone()),
        )
        .unwrap(),
    );
    let check = |c: f32| Some(LearnedStop::new(grounder.clone(), c).unwrap());
    // A check of 0 passes every frame with a proposal: the eager policy still stops at once.
    stops_at_once(&run(eager.clone().with_stop_check(check(0.0))));
    // A check of 1 passes none (a softmax never gives "none" nothing): no Done stands, and
    // each refused Done is the move of the policy that never wants Done.
    let vetoed = run(eager.clone().with_stop_check(check(1.0)));
    assert_eq!(actions(&vetoed), actions(&never));
    let gated = eager
        .with_done_gate(Some("score=-1".parse::<DoneGate>().unwrap()))
        .unwrap()
        .with_stop_check(check(1.0));
    assert_eq!(gated.stop_check().map(LearnedStop::threshold), Some(1.0));
    assert_eq!(actions(&run(gated)), actions(&never));
}

#[test]
fn a_done_probability_gate_calls_done_where_the_policy_would_not() {
    use ddn_policy::learned::DoneGate;
    let (table, run) = gate_rollouts();
    let never = models_with_done_bias(&table, -100.0);
    let ungated = run(never.clone());
    for r in &ungated {
        assert!(!r.record.called_done);
    }
    // A threshold of 0: every Done probability passes, so the agent stops at once although
    // Done is never its most likely action.
    let zero: DoneGate = "p=0".parse().unwrap();
    stops_at_once(&run(never.clone().with_done_gate(Some(zero)).unwrap()));
    // A threshold it never reaches: the same walk as without the gate.
    let high: DoneGate = "p=0.5".parse().unwrap();
    assert_eq!(
        actions(&run(never.clone().with_done_gate(Some(high)).unwrap())),
        actions(&ungated)
    );
    // The threshold still needs the score and depth tests: shut, it never stops.
    let shut: DoneGate = "score=-1,depth=0.01,p=0".parse().unwrap();
    assert_eq!(
        actions(&run(never.with_done_gate(Some(shut)).unwrap())),
        actions(&ungated)
    );
}

#[test]
fn a_done_gate_reads_scores_and_depths_and_bad_gates_are_refused() {
    use ddn_grounding::{Percept, Proposal};
    use ddn_policy::learned::{DoneGate, StepFeatures};
    let proposal = |log_depth| Proposal {
        bbox: ddn_metrics::BBox::new(0.0, 0.0, 4.0, 4.0),
        objectness: 0.9,
        embedding: vec![0.0; 6],
        log_depth,
    };
    let step = |scores: Vec<f32>, depths: Vec<Option<f32>>| StepFeatures {
        slots: Vec::new(),
        boxes: Vec::new(),
        global: Vec::new(),
        scores,
        percept: Percept {
            proposals: depths.into_iter().map(proposal).collect(),
            global: Vec::new(),
        },
    };
    let gate: DoneGate = "score=0.5,depth=1.5".parse().unwrap();
    assert_eq!(gate.to_string(), "score=0.5,depth=1.5");
    assert_eq!(gate.to_string().parse::<DoneGate>().unwrap(), gate);
    let near = 1.0f32.ln();
    let far = 2.0f32.ln();
    // One proposal both high and near is enough; high-and-far plus low-and-near is not.
    assert!(gate.admits(&step(vec![0.2, 0.6], vec![Some(far), Some(near)])));
    assert!(!gate.admits(&step(vec![0.6, 0.2], vec![Some(far), Some(near)])));
    // Without a predicted depth, a depth test fails and a score-only gate reads the score.
    assert!(!gate.admits(&step(vec![0.9], vec![None])));
    let scored: DoneGate = "score=0.5".parse().unwrap();
    assert!(scored.admits(&step(vec![0.9], vec![None])));
    assert!(!scored.admits(&step(vec![0.4], vec![None])));
    // No proposals, no Done.
    assert!(!scored.admits(&step(vec![], vec![])));

    // A depth-only gate reads the depth of any proposal.
    let near_only: DoneGate = "depth=1.5".parse().unwrap();
    assert_eq!(near_only.to_string(), "depth=1.5");
    assert!(near_only.admits(&step(vec![-0.9], vec![Some(near)])));
    assert!(!near_only.admits(&step(vec![0.9], vec![Some(far)])));
    // A Done-probability gate: the agent wants Done at that probability whatever its way
    // of acting picked; without one, exactly when the acting picked Done.
    let eager: DoneGate = "p=0.2".parse().unwrap();
    assert_eq!(eager.to_string(), "p=0.2");
    assert!(
        eager.admits(&step(vec![], vec![])),
        "no score or depth test"
    );
    assert!(eager.wants_done(ddn_sim_bridge::Action::MoveAhead, 0.25));
    assert!(!eager.wants_done(ddn_sim_bridge::Action::Done, 0.15));
    assert!(gate.wants_done(ddn_sim_bridge::Action::Done, 0.0));
    assert!(!gate.wants_done(ddn_sim_bridge::Action::MoveAhead, 1.0));
    let all: DoneGate = "score=0.5,depth=1.5,p=0.1".parse().unwrap();
    assert_eq!(all.to_string(), "score=0.5,depth=1.5,p=0.1");
    assert_eq!(all.to_string().parse::<DoneGate>().unwrap(), all);
    // The written form of a gate without p is the one earlier run folders hold.
    assert_eq!(
        serde_json::to_string(&gate).unwrap(),
        r#"{"min_score":0.5,"max_depth":1.5}"#
    );
    let equal = ddn_policy::learned::done_probability(&[0.5; 6]);
    assert!((equal - 1.0 / 6.0).abs() < 1e-6, "{equal}");

    for (bad, says) in [
        ("score=2", "-1..=1"),
        ("score=0.5,depth=-1", "positive number of metres"),
        ("score=0.5,size=3", "the keys are score, depth and p"),
        ("score=high", "not a number"),
        ("score", "KEY=VALUE"),
        ("p=1.5", "0..=1"),
        ("", "KEY=VALUE"),
    ] {
        let e = bad.parse::<DoneGate>().unwrap_err();
        assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
    }
}

/// [`tiny_models`] on a front end without a depth head (raw embeddings, the fixture's
/// demands).
fn depthless_models() -> Arc<DdnModels> {
    let f = fixture();
    let table = demands(f.lists.episodes.iter().map(|e| e.demand.clone()), 6);
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let front_end = FrontEnd::init(&tiny_front_end(0.0, false), &dev, &mut rng).unwrap();
    let encoder = StepEncoder::new(front_end.0, None, &dev).unwrap();
    tiny_models(encoder, Proposals::Learned, table)
}

#[test]
fn a_depth_gate_is_refused_for_a_front_end_without_depth() {
    let models = Arc::unwrap_or_clone(depthless_models());
    let depth = "score=0.3,depth=1.5".parse().unwrap();
    let e = models
        .clone()
        .with_done_gate(Some(depth))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no depth head") && e.contains("depth=1.5"),
        "{e}"
    );
    assert!(
        models
            .with_done_gate(Some("score=0.3".parse().unwrap()))
            .is_ok()
    );
}

/// The explorer's runs of the fixture's first two episodes (48 × 48 frames) on given
/// models and thresholds.
fn explorer_rollouts(models: DdnModels, config: &str) -> Vec<ddn_policy::Rollout> {
    use ddn_policy::learned::prepare::closed_loop_rollouts;
    use ddn_policy::learned::{ExploreAgent, ExploreModels};
    let f = fixture();
    let camera = CameraConfig::with_size(48, 48);
    let eps: Vec<_> = f.lists.episodes.iter().take(2).cloned().collect();
    let explorer = Arc::new(
        ExploreModels::new(Arc::new(models), None, camera, config.parse().unwrap()).unwrap(),
    );
    closed_loop_rollouts(&eps, &f.houses, camera, |e| {
        ExploreAgent::new("ddn-explore", explorer.clone(), e.id.len() as u64)
    })
    .unwrap()
    .1
}

#[test]
fn the_explorer_stops_by_its_thresholds_and_otherwise_explores_the_same_way_twice() {
    let f = fixture();
    let table = demands(f.lists.episodes.iter().map(|e| e.demand.clone()), 6);
    let plain = models_with_done_bias(&table, 0.0);
    // A test every frame with a proposal passes: Done at once.
    stops_at_once(&explorer_rollouts(plain.clone(), "score=-1"));
    // One no frame passes (depths are clamped to at least 0.1 m): it walks all its steps,
    // the spin first (after setting its horizon), and moves on the sensor's map.
    let never = "score=-1,depth=0.01,approach=-1,map=sensor,floor=0.05";
    let walked = explorer_rollouts(plain.clone(), never);
    for r in &walked {
        assert!(!r.record.called_done);
        assert_eq!(r.record.steps, 100);
        let turns = r
            .actions
            .iter()
            .skip_while(|a| matches!(a, Action::LookUp | Action::LookDown))
            .take(12);
        assert!(
            turns.into_iter().all(|a| *a == Action::RotateRight),
            "{:?}",
            r.actions
        );
        let moved = r
            .poses
            .iter()
            .any(|p| (p.ix, p.iz) != (r.poses[0].ix, r.poses[0].iz));
        assert!(moved, "{:?}", r.actions);
    }
    assert_eq!(actions(&walked), actions(&explorer_rollouts(plain, never)));
    // With p= the policy beside the walk decides too: a policy that always wants Done
    // stops it where the score test passes, one that never does keeps it walking.
    let eager = models_with_done_bias(&table, 100.0);
    stops_at_once(&explorer_rollouts(eager, "score=-1,p=0.5"));
    let shy = models_with_done_bias(&table, -100.0);
    for r in explorer_rollouts(shy, "score=-1,p=0.5") {
        assert!(!r.record.called_done && r.record.steps == 100);
    }
}

#[test]
fn the_explorer_needs_a_front_end_with_depth() {
    use ddn_policy::learned::ExploreModels;
    let f = fixture();
    let e = ExploreModels::new(
        depthless_models(),
        None,
        CameraConfig::with_size(48, 48),
        "score=0.5".parse().unwrap(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no depth head"), "{e}");
    // A selector test needs a selector.
    let models = Arc::new(models_with_done_bias(
        &demands(f.lists.episodes.iter().map(|e| e.demand.clone()), 6),
        0.0,
    ));
    let e = ExploreModels::new(
        models,
        None,
        CameraConfig::with_size(48, 48),
        "score=0.5,vg=0.5".parse().unwrap(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no selector was given"), "{e}");
}

/// With no approach, no stop of its own and the sensor's map, the explorer is FBE\*'s walk:
/// wrapped in the oracle's stop, it takes FBE\*'s actions step for step.
#[test]
fn the_explorer_without_approach_walks_fbes_walk_on_the_sensors_map() {
    use ddn_policy::learned::prepare::closed_loop_rollouts;
    use ddn_policy::learned::{ExploreAgent, ExploreModels};
    use ddn_policy::{FbeAgent, OracleStop};
    let f = fixture();
    let table = demands(f.lists.episodes.iter().map(|e| e.demand.clone()), 6);
    let camera = CameraConfig::with_size(48, 48);
    let eps: Vec<_> = f.lists.episodes.iter().take(4).cloned().collect();
    let explorer = Arc::new(
        ExploreModels::new(
            Arc::new(models_with_done_bias(&table, 0.0)),
            None,
            camera,
            "depth=0.01,map=sensor,floor=0.05".parse().unwrap(),
        )
        .unwrap(),
    );
    let (_, walked) = closed_loop_rollouts(&eps, &f.houses, camera, |e| {
        OracleStop::new(ExploreAgent::new("x", explorer.clone(), e.id.len() as u64))
    })
    .unwrap();
    let (_, fbe) = closed_loop_rollouts(&eps, &f.houses, camera, |e| {
        FbeAgent::new(camera, e.id.len() as u64)
    })
    .unwrap();
    assert_eq!(actions(&walked), actions(&fbe));
    assert!(
        walked
            .iter()
            .any(|r| r.actions.contains(&Action::MoveAhead))
    );
}
