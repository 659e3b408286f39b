//! The ProcTHOR house loader on real files and on broken ones.

use std::sync::Arc;

use ddn_dataset::ObjectType;
use ddn_sim_bridge::house::HoleKind;
use ddn_sim_bridge::{PreparedHouse, RoomType, SimError, conformance, load_house, parse_house};

#[test]
fn train_4_loads_with_its_rooms_doors_and_objects() {
    let Some(p) = crate::sample("train_4.json") else {
        return;
    };
    let l = load_house(&p).unwrap();
    let h = &l.house;
    let types: Vec<RoomType> = h.rooms.iter().map(|r| r.room_type).collect();
    assert_eq!(
        types,
        [
            RoomType::Bedroom,
            RoomType::Bathroom,
            RoomType::Kitchen,
            RoomType::LivingRoom
        ]
    );
    // 97 objects in the file (41 top level, 56 children), plus 3 doors and 4 windows.
    assert_eq!(h.objects.len(), 97 + 3 + 4, "warnings: {:?}", l.warnings);
    let holes: Vec<HoleKind> = h
        .walls
        .iter()
        .flat_map(|w| w.holes.iter().map(|x| x.kind))
        .collect();
    assert_eq!(holes.iter().filter(|k| **k == HoleKind::Door).count(), 3);
    assert_eq!(holes.iter().filter(|k| **k == HoleKind::Window).count(), 4);
    // 38 wall faces (24 room-side, 14 exterior) over 18 distinct boundaries: each once.
    assert_eq!(h.walls.len(), 18);
    let bed = h.objects.iter().find(|o| o.id == "Bed|4|0|0").unwrap();
    assert_eq!(bed.object_type, ObjectType::Bed);
    assert_eq!(bed.asset_id.as_deref(), Some("Bed_9"));
    assert_eq!(bed.yaw_deg, 180.0);
    let pillow = h.objects.iter().find(|o| o.id == "Pillow|4|0|1").unwrap();
    assert_eq!(
        pillow.parent.map(|i| h.objects[i].id.as_str()),
        Some("Bed|4|0|0")
    );
    assert!(l.agent.is_some());
    // The loaded house is navigable and passes the conformance suite.
    let house = Arc::new(l.house);
    let prepared = PreparedHouse::new(house.clone()).unwrap();
    assert!(prepared.nav.free_count() > 10_000);
    let start = conformance::a_start(&house).unwrap();
    let make = || {
        ddn_sim_bridge::EmbeddedSim::new(ddn_sim_bridge::SimConfig::default(), prepared.clone())
            .unwrap()
    };
    conformance::run_all(make, &start).unwrap();
}

#[test]
fn house_3703_loads() {
    let Some(p) = crate::sample("house_3703.json") else {
        return;
    };
    let l = load_house(&p).unwrap();
    assert_eq!(l.house.rooms.len(), 2);
    assert_eq!(
        l.house.objects.len(),
        39 + 2 + 1,
        "warnings: {:?}",
        l.warnings
    );
    PreparedHouse::new(Arc::new(l.house)).unwrap();
}

#[test]
fn empty_and_legacy_houses_give_clear_errors() {
    if let Some(p) = crate::sample("empty_house.json") {
        let e = load_house(&p).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, SimError::InvalidHouse { .. }), "{msg}");
        assert!(
            msg.contains("empty_house.json") && msg.contains("rooms") && msg.contains("no rooms"),
            "{msg}"
        );
    }
    if let Some(p) = crate::sample("house_full.json") {
        // The older hand-written format has no roomType: a schema error with its position.
        let msg = load_house(&p).unwrap_err().to_string();
        assert!(
            msg.contains("house_full.json:") && msg.contains("roomType"),
            "{msg}"
        );
    }
}

const ROOM: &str = r#"{"id": "room|1", "roomType": "Kitchen", "floorPolygon": [{"x": 0, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 4}, {"x": 0, "y": 0, "z": 4}]}"#;

#[test]
fn malformed_houses_name_the_element() {
    let e = parse_house("{\"rooms\": [\n  {\"id\": 3}\n]}", "bad.json")
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("bad.json:2:"), "{e}");

    let two = r#"{"rooms": [{"id": "room|1", "roomType": "Kitchen", "floorPolygon": [{"x": 0, "z": 0}, {"x": 1, "z": 0}]}]}"#;
    let e = parse_house(two, "two.json").unwrap_err().to_string();
    assert!(
        e.contains("two.json")
            && e.contains("rooms[0] (room|1).floorPolygon")
            && e.contains("at least 3"),
        "{e}"
    );

    let bow = r#"{"rooms": [{"id": "r", "roomType": "Kitchen", "floorPolygon": [{"x": 0, "z": 0}, {"x": 1, "z": 1}, {"x": 1, "z": 0}, {"x": 0, "z": 1}]}]}"#;
    let e = parse_house(bow, "bow.json").unwrap_err().to_string();
    assert!(e.contains("not a simple closed ring"), "{e}");

    let kind = ROOM.replace("Kitchen", "Garage");
    let e = parse_house(&format!("{{\"rooms\": [{kind}]}}"), "k.json")
        .unwrap_err()
        .to_string();
    assert!(e.contains("roomType") && e.contains("Garage"), "{e}");

    let outside = format!(
        r#"{{"rooms": [{ROOM}], "objects": [{{"id": "Chair|1|0", "assetId": "Chair_1", "position": {{"x": 9, "y": 0.5, "z": 9}}}}]}}"#
    );
    let e = parse_house(&outside, "o.json").unwrap_err().to_string();
    assert!(
        e.contains("objects[0] (Chair|1|0)") && e.contains("outside every room"),
        "{e}"
    );

    // A room too small for the agent: loads, but has no reachable floor.
    let tiny = r#"{"rooms": [{"id": "t", "roomType": "Bathroom", "floorPolygon": [{"x": 0, "z": 0}, {"x": 0.3, "z": 0}, {"x": 0.3, "z": 0.3}, {"x": 0, "z": 0.3}]}],
                   "walls": [{"id": "w", "polygon": [{"x": 0, "y": 0, "z": 0}, {"x": 0.3, "y": 0, "z": 0}, {"x": 0.3, "y": 2.5, "z": 0}]}]}"#;
    let l = parse_house(tiny, "tiny.json").unwrap();
    let e = PreparedHouse::new(Arc::new(l.house))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("tiny.json") && e.contains("no floor position is free"),
        "{e}"
    );
}

#[test]
fn unknown_assets_fall_back_with_a_warning() {
    let h = format!(
        r#"{{"rooms": [{ROOM}], "objects": [
            {{"id": "Chair|1|0", "assetId": "Chair_Nonexistent", "position": {{"x": 1, "y": 0.5, "z": 1}}}},
            {{"id": "asset_0", "assetId": "CleaningTable", "position": {{"x": 2, "y": 0.5, "z": 2}}}}
        ]}}"#
    );
    let l = parse_house(&h, "w.json").unwrap();
    assert_eq!(l.house.objects.len(), 1);
    assert_eq!(l.house.objects[0].object_type, ObjectType::Chair);
    assert!(
        l.warnings
            .iter()
            .any(|w| w.contains("unknown assetId") && w.contains("typical size of Chair")),
        "{:?}",
        l.warnings
    );
    assert!(
        l.warnings
            .iter()
            .any(|w| w.contains("CleaningTable") && w.contains("skipped")),
        "{:?}",
        l.warnings
    );
}
