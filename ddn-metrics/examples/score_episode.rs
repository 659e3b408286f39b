//! Judges one episode by the DDN rules and prints the paper's table row:
//! `cargo run -p ddn-metrics --example score_episode`.

use ddn_metrics::{BBox, EpisodeRecord, Judge, ObjectFact, ResultsTable, Setting, Summary};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // The agent called Done 1.2 m from a mug in view and named a box close to the mug's.
    let record = EpisodeRecord {
        episode_id: "demo/0".into(),
        setting: Setting::UnseenHouseUnseenInstruction,
        seed: 0,
        demand: "I am thirsty.".into(),
        satisfying_types: vec!["Cup".into(), "Mug".into()],
        called_done: true,
        steps: 9,
        objects: vec![ObjectFact {
            object_id: "Mug|surface|3|7".into(),
            object_type: "Mug".into(),
            distance_m: 1.2,
            in_frame: true,
            bbox: Some(BBox::new(100.0, 120.0, 140.0, 170.0)),
        }],
        predicted_box: Some(BBox::new(102.0, 118.0, 141.0, 168.0)),
        path: vec![[0.0, 0.0], [0.0, 0.25], [0.0, 0.5], [0.0, 0.75]],
        shortest_path_m: 0.5,
        failure: None,
    };
    let score = Judge::DDN.score(&record);
    println!(
        "navigation success {}, selection success {}, SPL {:.3}",
        score.navigation, score.selection, score.spl
    );
    let mut table = ResultsTable::default();
    table.push("demo agent", Summary::from_records([&record], Judge::DDN)?);
    print!("{}", table.to_markdown());
    Ok(())
}
