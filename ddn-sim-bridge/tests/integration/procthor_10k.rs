//! ProcTHOR-10K's dataset files: JSON lines, gzip or plain, read by index; and the first
//! release's schema 0.0.1 (openings as boundingBox + assetOffset, ids of room numbers).

use std::io::Write;

use ddn_sim_bridge::house::HoleKind;
use ddn_sim_bridge::{SimError, load_house, load_house_lines};
use serde_json::{Value, json};

/// `house` (schema 1.0.0) rewritten the way ProcTHOR-10K's first release wrote it:
/// openings as `boundingBox {min, max}` with `assetOffset`, object ids without their type.
fn to_schema_0_0_1(mut house: Value) -> Value {
    house["metadata"]["schema"] = json!("0.0.1");
    for list in ["doors", "windows"] {
        for d in house[list].as_array_mut().unwrap() {
            let d = d.as_object_mut().unwrap();
            let hole = d.remove("holePolygon").unwrap();
            d.insert(
                "boundingBox".into(),
                json!({"min": hole[0], "max": hole[1]}),
            );
            let at = d.remove("assetPosition").unwrap();
            d.insert("assetOffset".into(), at);
        }
    }
    fn strip(o: &mut Value) {
        let id = o["id"].as_str().unwrap().to_owned();
        let rest = id
            .split_once('|')
            .map_or(id.as_str(), |(_, r)| r)
            .to_owned();
        o["id"] = json!(rest);
        if let Some(c) = o.get_mut("children").and_then(Value::as_array_mut) {
            c.iter_mut().for_each(strip);
        }
    }
    house["objects"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .for_each(strip);
    house
}

fn write_lines(path: &std::path::Path, lines: &[String], gzip: bool) {
    let text = lines.join("\n") + "\n";
    if gzip {
        let f = std::fs::File::create(path).unwrap();
        let mut z = flate2::write::GzEncoder::new(f, flate2::Compression::fast());
        z.write_all(text.as_bytes()).unwrap();
        z.finish().unwrap();
    } else {
        std::fs::write(path, text).unwrap();
    }
}

#[test]
fn procthor_10k_lines_load_by_index_gzip_or_plain_in_both_schemas() {
    let (Some(t4), Some(h3703)) = (
        crate::sample("train_4.json"),
        crate::sample("house_3703.json"),
    ) else {
        return;
    };
    let new: Value = serde_json::from_str(&std::fs::read_to_string(&t4).unwrap()).unwrap();
    let old = to_schema_0_0_1(new.clone());
    let other: Value = serde_json::from_str(&std::fs::read_to_string(&h3703).unwrap()).unwrap();
    let lines: Vec<String> = [&new, &other, &old]
        .iter()
        .map(|v| serde_json::to_string(v).unwrap())
        .collect();
    let dir = tempfile::tempdir().unwrap();
    // The name does not decide: gzip is found by its magic bytes.
    let gz = dir.path().join("train.jsonl.gz");
    let plain = dir.path().join("plain.data");
    write_lines(&gz, &lines, true);
    write_lines(&plain, &lines, false);
    let reference = load_house(&t4).unwrap().house;
    for file in [&gz, &plain] {
        let got = load_house_lines(file, &[2, 0]).unwrap();
        assert_eq!(got.iter().map(|h| h.index).collect::<Vec<_>>(), [0, 2]);
        assert_eq!(got[0].json, lines[0]);
        for h in &got {
            let house = &h.house.house;
            // Same geometry and the same types, whichever schema wrote it.
            assert_eq!(house.rooms, reference.rooms);
            assert_eq!(house.walls, reference.walls, "house {}", h.index);
            let mut types: Vec<_> = house.objects.iter().map(|o| o.object_type).collect();
            let mut want: Vec<_> = reference.objects.iter().map(|o| o.object_type).collect();
            types.sort();
            want.sort();
            assert_eq!(types, want, "house {}: {:?}", h.index, h.house.warnings);
            assert!(
                h.house.warnings.iter().all(|w| !w.contains("schema")),
                "{:?}",
                h.house.warnings
            );
        }
        // The old house's ids are room numbers; their types came from the asset database.
        let bed = got[1]
            .house
            .house
            .objects
            .iter()
            .find(|o| o.id == "4|0|0")
            .unwrap();
        assert_eq!(bed.object_type, ddn_dataset::ObjectType::Bed);
        let doors = got[1].house.house.walls.iter().flat_map(|w| &w.holes);
        assert_eq!(doors.filter(|h| h.kind == HoleKind::Door).count(), 3);
        assert!(got[1].house.house.name.contains("line 3 (house 2)"));
    }
    // Past the end: how many houses there are.
    let e = load_house_lines(&gz, &[1, 3, 7]).unwrap_err().to_string();
    assert!(
        e.contains("train.jsonl.gz") && e.contains("house 3, 7") && e.contains("has 3 houses"),
        "{e}"
    );
    assert!(load_house_lines(&gz, &[]).unwrap().is_empty());
}

#[test]
fn a_bad_line_or_a_house_of_neither_schema_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let room = r#"{"id": "room|1", "roomType": "Kitchen", "floorPolygon": [{"x": 0, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 4}, {"x": 0, "y": 0, "z": 4}]}"#;
    let wall = r#"{"id": "wall|1|0|0|4|0", "polygon": [{"x": 0, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 0}, {"x": 4, "y": 2.5, "z": 0}, {"x": 0, "y": 2.5, "z": 0}]}"#;
    let good = format!(r#"{{"rooms": [{room}], "walls": [{wall}]}}"#);
    let neither = format!(
        r#"{{"rooms": [{room}], "walls": [{wall}], "doors": [{{"id": "door|1|2", "wall0": "wall|1|0|0|4|0", "assetId": "Doorway_1"}}]}}"#
    );
    let f = dir.path().join("val.jsonl");
    write_lines(&f, &[good.clone(), "{\"rooms\": [}".into(), neither], false);
    assert_eq!(load_house_lines(&f, &[0]).unwrap().len(), 1);
    let e = load_house_lines(&f, &[1]).unwrap_err();
    assert!(matches!(e, SimError::Json { line: 2, .. }), "{e}");
    assert!(
        e.to_string().starts_with(&format!("{}:2:", f.display())),
        "{e}"
    );
    let e = load_house_lines(&f, &[2]).unwrap_err().to_string();
    assert!(
        e.contains("line 3 (house 2)")
            && e.contains("doors[0] (door|1|2)")
            && e.contains("holePolygon")
            && e.contains("boundingBox"),
        "{e}"
    );
    let missing = load_house_lines(dir.path().join("nope.jsonl.gz"), &[0]).unwrap_err();
    assert!(matches!(missing, SimError::Io { .. }), "{missing}");
}
