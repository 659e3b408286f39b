//! Whatever a house file holds, loading it gives an error or a house that prepares and
//! renders — never a panic, never an unbounded allocation (proptest, issue 10). Inputs:
//! arbitrary bytes, byte edits of real ProcTHOR houses, arbitrary JSON values, and real
//! houses with numbers replaced (huge, infinite as f32, negative), keys deleted, values
//! replaced and arrays repeated. Case counts keep the whole file to a few seconds.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use ddn_sim_bridge::{
    CameraConfig, Frame, GeneratorConfig, PreparedHouse, Renderer, conformance, generate_house,
    load_house, parse_house,
};
use proptest::prelude::*;
use proptest::sample::{Index, select};
use serde_json::{Map, Value};

/// A small house with every part the loader reads, for checkouts without the samples.
const FALLBACK: &str = r#"{
 "metadata": {"schema": "1.0.0", "agent": {"horizon": 30, "position": {"x": 1, "y": 0.9, "z": 1}, "rotation": {"x": 0, "y": 90, "z": 0}}},
 "rooms": [
  {"id": "room|1", "roomType": "Kitchen", "floorPolygon": [{"x": 0, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 4}, {"x": 0, "y": 0, "z": 4}]},
  {"id": "room|2", "roomType": "LivingRoom", "floorPolygon": [{"x": 4, "y": 0, "z": 0}, {"x": 8, "y": 0, "z": 0}, {"x": 8, "y": 0, "z": 4}, {"x": 4, "y": 0, "z": 4}]}
 ],
 "walls": [
  {"id": "wall|1|4|0|4|4", "polygon": [{"x": 4, "y": 0, "z": 0}, {"x": 4, "y": 0, "z": 4}, {"x": 4, "y": 2.5, "z": 4}, {"x": 4, "y": 2.5, "z": 0}]},
  {"id": "wall|exterior|0|0|8|0", "polygon": [{"x": 0, "y": 0, "z": 0}, {"x": 8, "y": 0, "z": 0}, {"x": 8, "y": 2.5, "z": 0}, {"x": 0, "y": 2.5, "z": 0}]},
  {"id": "wall|2|8|0|8|4", "empty": true, "polygon": [{"x": 8, "y": 0, "z": 0}, {"x": 8, "y": 0, "z": 4}]}
 ],
 "doors": [{"id": "door|1|2", "assetId": "Doorway_1", "wall0": "wall|1|4|0|4|4", "wall1": "wall|2|4|0|4|4",
            "holePolygon": [{"x": 1, "y": 0, "z": 0}, {"x": 2, "y": 2.1, "z": 0}], "assetPosition": {"x": 1.5, "y": 1.05, "z": 0}}],
 "windows": [{"id": "window|1|0", "assetId": "Window_Fixed_36x48", "wall0": "wall|exterior|0|0|8|0",
              "holePolygon": [{"x": 5, "y": 0.9, "z": 0}, {"x": 6, "y": 2.0, "z": 0}]}],
 "objects": [
  {"id": "DiningTable|1|0", "assetId": "Dining_Table_1", "position": {"x": 2, "y": 0.4, "z": 2.5}, "rotation": {"x": 0, "y": 90, "z": 0},
   "children": [{"id": "Mug|surface|1|1", "assetId": "Mug_1", "position": {"x": 2, "y": 0.85, "z": 2.5}}]},
  {"id": "Painting|2|0", "assetId": "Painting_Unknown", "position": {"x": 6, "y": 1.5, "z": 0.05}}
 ]
}"#;

/// The houses mutations start from: the real samples where the checkout has them, and the
/// fallback; each with the JSON pointers of all its nodes and of its numbers.
struct Base {
    text: String,
    value: Value,
    nodes: Vec<String>,
    numbers: Vec<String>,
}

fn bases() -> &'static [Base] {
    static B: OnceLock<Vec<Base>> = OnceLock::new();
    B.get_or_init(|| {
        let mut texts = vec![FALLBACK.to_owned()];
        for name in ["house_3703.json", "train_4.json"] {
            if let Some(p) = crate::sample(name) {
                texts.push(std::fs::read_to_string(p).unwrap());
            }
        }
        texts
            .into_iter()
            .map(|text| {
                let value: Value = serde_json::from_str(&text).unwrap();
                let (mut nodes, mut numbers) = (Vec::new(), Vec::new());
                pointers(&value, String::new(), &mut nodes, &mut numbers);
                Base {
                    text,
                    value,
                    nodes,
                    numbers,
                }
            })
            .collect()
    })
}

/// The keys the loader reads; edits elsewhere (materials, colours, lights) would change
/// nothing.
const READ: [&str; 25] = [
    "metadata",
    "schema",
    "agent",
    "horizon",
    "position",
    "rotation",
    "rooms",
    "id",
    "roomType",
    "floorPolygon",
    "walls",
    "polygon",
    "empty",
    "doors",
    "windows",
    "assetId",
    "wall0",
    "wall1",
    "holePolygon",
    "assetPosition",
    "objects",
    "children",
    "x",
    "y",
    "z",
];

/// Collects the JSON pointers of every node the loader reads, and of its numbers.
fn pointers(v: &Value, at: String, nodes: &mut Vec<String>, numbers: &mut Vec<String>) {
    if v.is_number() {
        numbers.push(at.clone());
    }
    match v {
        Value::Object(m) => {
            for (k, c) in m.iter().filter(|(k, _)| READ.contains(&k.as_str())) {
                pointers(c, format!("{at}/{k}"), nodes, numbers);
            }
        }
        Value::Array(a) => {
            for (k, c) in a.iter().enumerate() {
                pointers(c, format!("{at}/{k}"), nodes, numbers);
            }
        }
        _ => {}
    }
    nodes.push(at);
}

/// What the simulator makes of `text`: an error, or a house that prepares and renders. A
/// panic anywhere fails the property.
fn load(text: &str) {
    if let Ok(l) = parse_house(text, "fuzz.json") {
        prepare_and_render(l.house);
    }
}

fn prepare_and_render(house: ddn_sim_bridge::House) {
    let house = Arc::new(house);
    if let Ok(p) = PreparedHouse::new(house.clone()) {
        let start = conformance::a_start(&house).unwrap();
        let mut r = Renderer::new(CameraConfig::with_size(24, 24)).unwrap();
        let mut f = Frame::new(r.camera());
        r.render(&p.scene, &start.pose, &mut f);
        let _ = f.detections();
    }
}

/// A file of its own for each property, so that properties running in parallel do not share.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ddn-malformed-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Numbers that break naive geometry: huge, beyond f32 (read as infinity), negative, tiny,
/// just outside the limits, beyond i32 lattice ticks.
const SPECIAL: [f64; 18] = [
    1e30,
    -1e30,
    1e39,
    -1e39,
    1e308,
    -1e308,
    0.0,
    -1.0,
    -5.0,
    1e-30,
    0.1,
    1000.5,
    -1000.5,
    64.5,
    1e5,
    3e9,
    4_294_967_296.0,
    1.8e19,
];

const KEYS: [&str; 26] = [
    "rooms",
    "walls",
    "doors",
    "windows",
    "objects",
    "metadata",
    "agent",
    "schema",
    "id",
    "roomType",
    "floorPolygon",
    "polygon",
    "empty",
    "x",
    "y",
    "z",
    "wall0",
    "wall1",
    "holePolygon",
    "assetPosition",
    "assetId",
    "position",
    "rotation",
    "children",
    "horizon",
    "roomId",
];

const WORDS: [&str; 9] = [
    "Kitchen",
    "LivingRoom",
    "Bedroom",
    "Bathroom",
    "Chair_1",
    "Mug_1",
    "Chair|1|0",
    "wall|1|4|0|4|4",
    "1.0.0",
];

fn number(f: f64) -> Value {
    serde_json::Number::from_f64(f).map_or(Value::Null, Value::Number)
}

fn arb_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        select(&SPECIAL[..]).prop_map(number),
        (-20.0f64..20.0).prop_map(number),
        any::<i64>().prop_map(Value::from),
        select(&WORDS[..]).prop_map(|s| Value::String(s.into())),
        ".{0,6}".prop_map(Value::String),
    ];
    leaf.prop_recursive(4, 64, 6, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
            prop::collection::vec((select(&KEYS[..]), inner), 0..6).prop_map(|kv| {
                Value::Object(kv.into_iter().map(|(k, v)| (k.to_owned(), v)).collect())
            }),
        ]
    })
}

/// One edit of a JSON house.
#[derive(Clone, Debug)]
enum Edit {
    /// Replace a number with one of [`SPECIAL`].
    Number(Index, usize),
    /// Delete a key or an array element.
    Delete(Index),
    /// Replace any node with an arbitrary value.
    Replace(Index, Value),
    /// Repeat the elements of the array at or above a node to 70 times its length (at most
    /// 5,000), which pushes counts past the limits.
    Repeat(Index),
}

fn arb_edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        3 => (any::<Index>(), 0..SPECIAL.len()).prop_map(|(i, k)| Edit::Number(i, k)),
        1 => any::<Index>().prop_map(Edit::Delete),
        1 => (any::<Index>(), arb_value()).prop_map(|(i, v)| Edit::Replace(i, v)),
        1 => any::<Index>().prop_map(Edit::Repeat),
    ]
}

fn parent_and_key(pointer: &str) -> Option<(&str, &str)> {
    pointer
        .rfind('/')
        .map(|i| (&pointer[..i], &pointer[i + 1..]))
}

fn apply(v: &mut Value, base: &Base, edit: &Edit) {
    match edit {
        Edit::Number(i, k) => {
            if let Some(n) = v.pointer_mut(i.get::<String>(&base.numbers)) {
                *n = number(SPECIAL[*k]);
            }
        }
        Edit::Replace(i, new) => {
            if let Some(n) = v.pointer_mut(i.get::<String>(&base.nodes)) {
                *n = new.clone();
            }
        }
        Edit::Delete(i) => {
            let Some((parent, key)) = parent_and_key(i.get::<String>(&base.nodes)) else {
                return;
            };
            match v.pointer_mut(parent) {
                Some(Value::Object(m)) => {
                    m.remove(key);
                }
                Some(Value::Array(a)) => {
                    if let Some(k) = key.parse::<usize>().ok().filter(|k| *k < a.len()) {
                        a.remove(k);
                    }
                }
                _ => {}
            }
        }
        Edit::Repeat(i) => {
            let mut at = i.get::<String>(&base.nodes).as_str();
            loop {
                if let Some(Value::Array(a)) = v.pointer_mut(at) {
                    if !a.is_empty() {
                        let n = (a.len() * 70).min(5000);
                        let copy = a.clone();
                        a.extend(copy.iter().cycle().take(n - a.len()).cloned());
                    }
                    return;
                }
                match parent_and_key(at) {
                    Some((parent, _)) => at = parent,
                    None => return,
                }
            }
        }
    }
}

#[test]
fn the_bases_load() {
    for b in bases() {
        let l = parse_house(&b.text, "base.json").unwrap();
        PreparedHouse::new(Arc::new(l.house)).unwrap();
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_are_an_error_or_a_house(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        let path = scratch("bytes.json");
        std::fs::write(&path, &bytes).unwrap();
        if let Ok(l) = load_house(&path) {
            prepare_and_render(l.house);
        }
        load(&String::from_utf8_lossy(&bytes));
    }

    #[test]
    fn byte_edits_of_real_houses_are_an_error_or_a_house(
        b in any::<Index>(),
        edits in prop::collection::vec((any::<Index>(), any::<u8>(), 0u8..3), 1..6),
    ) {
        let mut bytes = b.get(bases()).text.clone().into_bytes();
        for (at, byte, kind) in edits {
            let k = at.index(bytes.len() + 1);
            match kind {
                0 if k < bytes.len() => bytes[k] = byte,
                1 if k < bytes.len() => { bytes.remove(k); }
                _ => bytes.insert(k, byte),
            }
        }
        let path = scratch("edited.json");
        std::fs::write(&path, &bytes).unwrap();
        if let Ok(l) = load_house(&path) {
            prepare_and_render(l.house);
        }
    }

    #[test]
    fn arbitrary_json_is_an_error_or_a_house(
        top in prop::collection::vec((select(&KEYS[..5]), prop::collection::vec(arb_value(), 0..4)), 0..5),
    ) {
        let house: Map<String, Value> =
            top.into_iter().map(|(k, v)| (k.to_owned(), Value::Array(v))).collect();
        load(&Value::Object(house).to_string());
    }

}

proptest! {
    // The richest source of houses that get past the parser, and the slowest (preparing
    // train_4.json takes about 80 ms): 96 cases, about 3 s.
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn edited_real_houses_are_an_error_or_a_house(
        b in any::<Index>(),
        edits in prop::collection::vec(arb_edit(), 1..5),
    ) {
        let base = b.get(bases());
        let mut v = base.value.clone();
        for e in &edits {
            apply(&mut v, base, e);
        }
        load(&v.to_string());
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_generator_configs_are_an_error_or_a_house(
        seed in 0u64..3_000_000,
        rooms in prop_oneof![3 => (1usize..=5, 5usize..=10), 1 => (0usize..12, 0usize..12)],
        cells in prop_oneof![
            3 => (1.4f32..2.0, 2.0f32..3.0),
            1 => (select(&[0.5f32, 1.0, 1.3, 1.4, f32::NAN, 1e30][..]), select(&[1.4f32, 3.0, 3.5, f32::INFINITY][..])),
        ],
        heights in prop_oneof![3 => (2.1f32..4.0, 0.5f32..2.1), 1 => (select(&[0.0f32, 1.0, 25.0, f32::NAN][..]), -1.0f32..4.0)],
        door_width in prop_oneof![3 => 0.3f32..1.2, 1 => select(&[0.0f32, -1.0, 1.3, f32::NAN][..])],
        probabilities in prop_oneof![
            3 => (0.0f32..=1.0, 0.0f32..=1.0, 0.5f32..3.0),
            1 => (-0.5f32..1.5, -0.5f32..1.5, select(&[0.0f32, -1.0, 1e30, f32::INFINITY][..])),
        ],
    ) {
        let cfg = GeneratorConfig {
            min_rooms: rooms.0,
            max_rooms: rooms.1,
            min_cell_m: cells.0,
            max_cell_m: cells.1,
            ceiling_m: heights.0,
            door_width_m: door_width,
            door_height_m: heights.1,
            open_plan: probabilities.0,
            window: probabilities.1,
            clutter: probabilities.2,
        };
        if let Ok(h) = generate_house(seed, &cfg) {
            prepare_and_render(h);
        }
    }
}
