//! Bad input gives an error that names the file and the place, never a panic.

use std::path::Path;

use ddn_dataset::{
    Dataset, DatasetError, DatasetStats, Demand, ObjectType, Split, Splits, official,
};
use proptest::prelude::*;
use proptest::sample::select;
use serde_json::Value;

/// A small valid dataset exported in the official layout.
fn small_folder() -> tempfile::TempDir {
    use ObjectType::*;
    let demands = vec![
        Demand {
            text: "I am thirsty.".into(),
            objects: vec![Cup, Mug],
            lg: vec!["glass".into(), "cup".into()],
        },
        Demand {
            text: "I want to sit down.".into(),
            objects: vec![Chair, Sofa],
            lg: vec!["bench".into()],
        },
        Demand {
            text: "I am cold.".into(),
            objects: vec![Bed],
            lg: vec!["blanket".into()],
        },
    ];
    let ids = |v: &[u32]| v.iter().map(|i| ddn_dataset::DemandId(*i)).collect();
    let splits = Splits::new([
        (Split::Seen, ids(&[0])),
        (Split::Unseen, ids(&[1])),
        (Split::AttributeTrain, ids(&[2])),
        (Split::AttributeVal, ids(&[0])),
        (Split::AttributeTest, ids(&[1])),
    ]);
    let ds = Dataset::new("small", demands, vec![], splits).unwrap();
    let dir = tempfile::tempdir().unwrap();
    official::export(&ds, dir.path()).unwrap();
    dir
}

fn rewrite(dir: &Path, file: &str, f: impl FnOnce(String) -> String) {
    let p = dir.join(file);
    let text = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, f(text)).unwrap();
}

#[test]
fn small_folder_loads() {
    let dir = small_folder();
    let (ds, _) = official::load(dir.path()).unwrap();
    assert_eq!(ds.demands().len(), 3);
}

#[test]
fn syntax_error_names_file_line_and_column() {
    let dir = small_folder();
    rewrite(dir.path(), "instruction.json", |t| {
        t.replacen("],", "],,", 1)
    });
    let e = official::load(dir.path()).unwrap_err();
    match &e {
        DatasetError::Json {
            path, line, column, ..
        } => {
            assert!(path.ends_with("instruction.json"));
            assert_eq!(*line, 5);
            assert!(*column > 0);
        }
        other => panic!("{other:?}"),
    }
    let msg = e.to_string();
    assert!(msg.contains("instruction.json:5:"), "{msg}");
}

#[test]
fn unknown_type_suggests_the_valid_name() {
    let dir = small_folder();
    rewrite(dir.path(), "instruction.json", |t| {
        t.replace("\"Sofa\"", "\"Sofaa\"")
    });
    let e = official::load(dir.path()).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            DatasetError::UnknownObjectInFile {
                line: 8,
                column: 9,
                ..
            }
        ),
        "{msg}"
    );
    assert!(msg.contains("instruction.json:8:9:"), "{msg}");
    assert!(
        msg.contains("Sofaa") && msg.contains("did you mean Sofa"),
        "{msg}"
    );
    assert!(
        msg.contains("I want to sit down."),
        "names the demand: {msg}"
    );

    let dir = small_folder();
    rewrite(dir.path(), "answer.json", |t| {
        t.replace("\"Mug\"", "\"Mugg\"")
    });
    let msg = official::load(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("answer.json:") && msg.contains("did you mean Mug"),
        "{msg}"
    );
}

#[test]
fn answer_that_is_not_the_inverse_is_an_error() {
    let dir = small_folder();
    rewrite(dir.path(), "answer.json", |t| {
        t.replacen("\"I am thirsty.\"", "\"I am cold.\"", 1)
    });
    let e = official::load(dir.path()).unwrap_err();
    let msg = e.to_string();
    // answer.json lists types in vocabulary order: Bed, Chair, Cup (line 8), ...
    assert!(
        matches!(e, DatasetError::Inconsistent { line: 8, .. }),
        "{msg}"
    );
    assert!(
        msg.contains("answer.json:8:") && msg.contains("Cup"),
        "{msg}"
    );
    assert!(msg.contains("missing [\"I am thirsty.\"]"), "{msg}");
}

#[test]
fn split_that_disagrees_with_instruction_json_is_an_error() {
    let dir = small_folder();
    rewrite(dir.path(), "instruction_unseen.json", |t| {
        t.replace("\"Sofa\"", "\"Stool\"")
    });
    let msg = official::load(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("instruction_unseen.json:2:"), "{msg}");
    assert!(
        msg.contains("[Chair, Stool]") && msg.contains("[Chair, Sofa]"),
        "{msg}"
    );

    let dir = small_folder();
    rewrite(dir.path(), "instruction_small.json", |t| {
        t.replace("I am thirsty.", "I am hungry.")
    });
    let msg = official::load(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("does not have"), "{msg}");
}

#[test]
fn duplicate_keys_and_wrong_shapes_are_errors() {
    let dir = small_folder();
    rewrite(dir.path(), "LGO_all.json", |t| {
        t.replacen('{', "{\n    \"I am cold.\": [],", 1)
    });
    let msg = official::load(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("appears twice") && msg.contains("LGO_all.json:"),
        "{msg}"
    );

    let dir = small_folder();
    std::fs::write(dir.path().join("answer.json"), "[1, 2]").unwrap();
    let msg = official::load(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("answer.json:1:"), "{msg}");
}

#[test]
fn missing_files_and_folders_are_named() {
    let dir = small_folder();
    std::fs::remove_file(dir.path().join("instruction_val_check.json")).unwrap();
    let msg = official::load(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("instruction_val_check.json"), "{msg}");
    let msg = official::load(dir.path().join("nope"))
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("nope") && msg.contains("official DDN layout"),
        "{msg}"
    );
}

#[test]
fn overlapping_seen_and_unseen_is_an_error() {
    let dir = small_folder();
    std::fs::copy(
        dir.path().join("instruction_small.json"),
        dir.path().join("instruction_unseen.json"),
    )
    .unwrap();
    std::fs::remove_file(dir.path().join("answer_unseen.json")).unwrap();
    let e = official::load(dir.path()).unwrap_err();
    assert!(matches!(e, DatasetError::SplitOverlap { .. }), "{e}");
}

#[test]
fn bundled_theme_errors_carry_positions() {
    let bad = "[\n  {\"demand\": \"I am thirsty.\", \"objects\": [\"Cupp\"], \"lg\": []}\n]";
    let e = ddn_dataset::bundled::parse_theme(Path::new("t.json"), bad).unwrap_err();
    let msg = e.to_string();
    assert!(msg.starts_with("t.json:2:"), "{msg}");
    assert!(msg.contains("did you mean Cup"), "{msg}");
}

/// Every file of the official layout, answer files included.
fn official_files() -> Vec<&'static str> {
    let mut v = vec![
        official::INSTRUCTION_FILE,
        official::ANSWER_FILE,
        official::LG_FILE,
    ];
    for split in Split::ALL {
        let (file, answer) = official::split_files(split);
        v.push(file);
        v.extend(answer);
    }
    v
}

#[test]
fn a_folder_of_empty_objects_is_an_error_naming_instruction_json() {
    let dir = small_folder();
    for f in official_files() {
        std::fs::write(dir.path().join(f), "{}").unwrap();
    }
    let e = official::load(dir.path()).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(&e, DatasetError::Empty { path, .. } if path.ends_with("instruction.json")),
        "{msg}"
    );
    assert!(
        msg.ends_with("instruction.json: lists no demand; a dataset needs at least one"),
        "{msg}"
    );
}

#[test]
fn an_empty_split_is_an_error_naming_its_file() {
    for split in Split::ALL {
        let dir = small_folder();
        let (file, _) = official::split_files(split);
        std::fs::write(dir.path().join(file), "{}").unwrap();
        let e = official::load(dir.path()).unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(&e, DatasetError::Empty { path, .. } if path.ends_with(file)),
            "{msg}"
        );
        assert!(
            msg.ends_with(&format!(
                "{file}: the {split} split lists no demand; each of the five splits needs at least one"
            )),
            "{msg}"
        );
    }
}

#[test]
fn export_refuses_an_empty_split_and_an_empty_dataset_is_no_dataset() {
    let d = Demand {
        text: "I am thirsty.".into(),
        objects: vec![ObjectType::Cup],
        lg: vec![],
    };
    let ds = Dataset::new("one", vec![d], vec![], Splits::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let e = official::export(&ds, dir.path()).unwrap_err();
    assert!(
        e.to_string()
            .contains("instruction_small.json: the seen split lists no demand"),
        "{e}"
    );
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    let e = Dataset::new("none", vec![], vec![], Splits::default()).unwrap_err();
    assert!(e.to_string().contains("at least one demand"), "{e}");
}

/// Names that reach the loader's deeper checks: the small folder's demands, object types,
/// LG names, and near misses.
const WORDS: [&str; 10] = [
    "I am thirsty.",
    "I want to sit down.",
    "I am cold.",
    "Cup",
    "Mug",
    "Chair",
    "Sofa",
    "Bed",
    "Sofaa",
    " glass ",
];

fn arb_json() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(Value::from),
        select(&WORDS[..]).prop_map(|s| Value::String(s.into())),
        "\\PC{0,6}".prop_map(Value::String),
    ];
    leaf.prop_recursive(3, 32, 5, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..5).prop_map(Value::Array),
            prop::collection::vec((select(&WORDS[..]), inner), 0..5).prop_map(|kv| {
                Value::Object(kv.into_iter().map(|(k, v)| (k.to_owned(), v)).collect())
            }),
        ]
    })
}

/// What one file of the folder is replaced with.
fn arb_contents() -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        prop::collection::vec(any::<u8>(), 0..256),
        arb_json().prop_map(|v| v.to_string().into_bytes()),
        // An object of demands, each with a list: the shape every file has.
        prop::collection::vec(
            (
                select(&WORDS[..]),
                prop::collection::vec(select(&WORDS[..]), 0..4)
            ),
            0..4
        )
        .prop_map(|kv| {
            let m: serde_json::Map<String, Value> = kv
                .into_iter()
                .map(|(k, v)| (k.to_owned(), Value::from(v)))
                .collect();
            Value::Object(m).to_string().into_bytes()
        }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    /// Whatever the official files hold, loading gives an error or a dataset (whose
    /// statistics and export work), never a panic.
    #[test]
    fn arbitrary_file_contents_are_an_error_or_a_dataset(
        edits in prop::collection::vec((0usize..11, arb_contents()), 1..4),
    ) {
        // A copy of one exported folder: exporting syncs every file, copying does not.
        static TEMPLATE: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
        let template = TEMPLATE.get_or_init(small_folder);
        let dir = tempfile::tempdir().unwrap();
        let files = official_files();
        for f in &files {
            std::fs::copy(template.path().join(f), dir.path().join(f)).unwrap();
        }
        for (f, bytes) in &edits {
            std::fs::write(dir.path().join(files[*f % files.len()]), bytes).unwrap();
        }
        if let Ok((ds, _)) = official::load(dir.path()) {
            let _ = DatasetStats::of(&ds);
            let out = tempfile::tempdir().unwrap();
            official::export(&ds, out.path()).unwrap();
        }
    }
}
