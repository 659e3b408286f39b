//! House input out of range is an error that names it, raised before anything is sized by
//! it (issue 10): a vertex at 1e30, a room 100 km across, an oversized file.

use std::sync::Arc;

use ddn_sim_bridge::limits::{MAX_EXTENT_M, MAX_HOUSE_FILE_BYTES};
use ddn_sim_bridge::{
    House, NavGrid, PreparedHouse, Room, RoomType, Scene, SimError, load_house, parse_house,
};

/// A kitchen with the given floor corners, as ProcTHOR JSON.
fn house_json(corners: &[(f64, f64)]) -> String {
    let pts: Vec<String> = corners
        .iter()
        .map(|(x, z)| format!(r#"{{"x": {x:e}, "y": 0, "z": {z:e}}}"#))
        .collect();
    format!(
        r#"{{"rooms": [{{"id": "room|1", "roomType": "Kitchen", "floorPolygon": [{}]}}]}}"#,
        pts.join(", ")
    )
}

/// The same kitchen built directly, bypassing the loader.
fn house(corners: &[(f32, f32)]) -> House {
    House {
        name: "direct".into(),
        rooms: vec![Room {
            id: "room|1".into(),
            room_type: RoomType::Kitchen,
            polygon: corners.iter().map(|&(x, z)| [x, z]).collect(),
        }],
        walls: Vec::new(),
        objects: Vec::new(),
        ceiling_m: 2.5,
    }
}

/// Navigation and rendering refuse `h` without building anything.
fn refused_everywhere(h: House, want: &str) {
    let e = NavGrid::try_build(&h).unwrap_err().to_string();
    assert!(e.contains(want), "{e}");
    assert_eq!(NavGrid::build(&h).free_count(), 0);
    let e = Scene::build(&h).unwrap_err().to_string();
    assert!(e.contains(want), "{e}");
    let e = PreparedHouse::new(Arc::new(h)).unwrap_err().to_string();
    assert!(e.contains(want), "{e}");
}

#[test]
fn a_vertex_at_1e30_is_an_error_naming_room_value_and_range() {
    let text = house_json(&[(0.0, 0.0), (1e30, 0.0), (4.0, 4.0), (0.0, 4.0)]);
    let e = parse_house(&text, "far.json").unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, SimError::InvalidHouse { .. }), "{msg}");
    assert_eq!(
        msg,
        "far.json: rooms[0] (room|1).floorPolygon[1].x: 1e30 m is outside the valid range \
         [-1000, 1000] m"
    );
    refused_everywhere(
        house(&[(0.0, 0.0), (1e30, 0.0), (4.0, 4.0), (0.0, 4.0)]),
        "rooms[0] (room|1).floorPolygon[1].x: 1e30 m",
    );
    // 1e39 is beyond f32: it reads as infinity, which is out of range too.
    let text = house_json(&[(0.0, 0.0), (1e39, 0.0), (4.0, 4.0), (0.0, 4.0)]);
    let msg = parse_house(&text, "inf.json").unwrap_err().to_string();
    assert!(msg.contains("floorPolygon[1].x: inf m is outside"), "{msg}");
}

#[test]
fn a_room_100_km_across_is_an_error_before_anything_is_allocated() {
    let km100 = [(0.0, 0.0), (1e5, 0.0), (1e5, 1e5), (0.0, 1e5)];
    let msg = parse_house(&house_json(&km100), "big.json")
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("big.json: rooms[0] (room|1).floorPolygon[1].x: 100000 m is outside"),
        "{msg}"
    );
    // Within the coordinate range but 1 km across: the extent rule names both ends.
    let km = [(-500.0, 0.0), (500.0, 0.0), (500.0, 10.0), (-500.0, 10.0)];
    let msg = parse_house(&house_json(&km), "wide.json")
        .unwrap_err()
        .to_string();
    assert_eq!(
        msg,
        format!(
            "wide.json: extent: floors and walls span x from -500 m (rooms[0] (room|1).floorPolygon) \
             to 500 m (rooms[0] (room|1).floorPolygon), 1000 m; a house may span at most \
             {MAX_EXTENT_M} m on each axis"
        )
    );
    let corners = km.map(|(x, z)| (x as f32, z as f32));
    refused_everywhere(house(&corners), "extent: floors and walls span x");
    // The largest valid house is navigable.
    let max = [(0.0, 0.0), (64.0, 0.0), (64.0, 64.0), (0.0, 64.0)];
    let l = parse_house(&house_json(&max), "max.json").unwrap();
    let p = PreparedHouse::new(Arc::new(l.house)).unwrap();
    assert_eq!(p.nav.extent().0, 1281);
}

#[test]
fn an_oversized_house_file_is_refused_before_it_is_read() {
    let dir = std::env::temp_dir().join(format!("ddn-limits-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("huge.json");
    // A sparse file: as large as the limit plus one byte, without writing 16 MiB.
    let f = std::fs::File::create(&path).unwrap();
    f.set_len(MAX_HOUSE_FILE_BYTES + 1).unwrap();
    drop(f);
    let e = load_house(&path).unwrap_err();
    let msg = e.to_string();
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(
        matches!(e, SimError::FileTooLarge { bytes, limit, .. }
            if bytes == MAX_HOUSE_FILE_BYTES + 1 && limit == MAX_HOUSE_FILE_BYTES),
        "{msg}"
    );
    assert!(
        msg.contains(
            "huge.json: 16777217 bytes is more than a house file may have (16777216 bytes"
        ),
        "{msg}"
    );
    // The same limit holds for text handed to the parser.
    let text = " ".repeat(MAX_HOUSE_FILE_BYTES as usize + 1);
    let e = parse_house(&text, "text.json").unwrap_err();
    assert!(matches!(e, SimError::FileTooLarge { .. }), "{e}");
}

#[test]
fn files_that_are_not_regular_are_read_only_up_to_the_limit() {
    // /dev/zero reports size 0 and never ends: the read stops at the limit.
    let zero = std::path::Path::new("/dev/zero");
    if !zero.exists() {
        return;
    }
    let e = load_house(zero).unwrap_err();
    assert!(matches!(e, SimError::FileTooLarge { .. }), "{e}");
}

#[test]
fn counts_are_limited() {
    let pts: Vec<(f64, f64)> = (0..65)
        .map(|k| {
            let a = k as f64 / 65.0 * std::f64::consts::TAU;
            (5.0 + 4.0 * a.cos(), 5.0 + 4.0 * a.sin())
        })
        .collect();
    let msg = parse_house(&house_json(&pts), "round.json")
        .unwrap_err()
        .to_string();
    assert_eq!(
        msg,
        "round.json: rooms[0] (room|1).floorPolygon: 65 points; at most 64 are valid"
    );
    let room = r#"{"id": "r", "roomType": "Kitchen", "floorPolygon": [{"x": 0, "z": 0}, {"x": 4, "z": 0}, {"x": 4, "z": 4}]}"#;
    let rooms = vec![room; 65].join(",");
    let msg = parse_house(&format!(r#"{{"rooms": [{rooms}]}}"#), "many.json")
        .unwrap_err()
        .to_string();
    assert_eq!(msg, "many.json: rooms: 65 rooms; at most 64 are valid");
    let chair =
        r#"{"id": "Chair|1|0", "assetId": "Chair_1", "position": {"x": 1, "y": 0.5, "z": 1}}"#;
    let objects = vec![chair; 4097].join(",");
    let msg = parse_house(
        &format!(r#"{{"rooms": [{room}], "objects": [{objects}]}}"#),
        "full.json",
    )
    .unwrap_err()
    .to_string();
    assert!(
        msg.starts_with("full.json: objects: 4097 objects; at most 4096 are valid"),
        "{msg}"
    );
}
