//! How each object type looks: a few coloured boxes inside its bounding box, and a colour
//! of its own. Shapes follow the silhouettes of ProcTHOR's assets (a table is a top on four
//! legs, a sofa a seat with a back and arms, a plant a pot under foliage) so that types can be
//! told apart from pixels by shape as well as by colour.

use ddn_dataset::ObjectType;

/// Which colour of the type a part takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tone {
    /// The type's main colour.
    Main,
    /// A darker shade of it (legs, frames).
    Dark,
    /// The type's second colour (cushions, screens, foliage, glass).
    Accent,
}

/// A box inside the unit cube of the object's bounding box: x left→right, y bottom→top,
/// z back→front (the object's front faces local +z).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Part {
    /// Minimum corner in `[0, 1]³`.
    pub min: [f32; 3],
    /// Maximum corner in `[0, 1]³`.
    pub max: [f32; 3],
    /// Its colour.
    pub tone: Tone,
}

const fn p(min: [f32; 3], max: [f32; 3], tone: Tone) -> Part {
    Part { min, max, tone }
}

use Tone::{Accent as A, Dark as D, Main as M};

const BOX: &[Part] = &[p([0.0; 3], [1.0; 3], M)];
const TABLE: &[Part] = &[
    p([0.0, 0.9, 0.0], [1.0, 1.0, 1.0], M),
    p([0.03, 0.0, 0.03], [0.11, 0.9, 0.11], D),
    p([0.89, 0.0, 0.03], [0.97, 0.9, 0.11], D),
    p([0.03, 0.0, 0.89], [0.11, 0.9, 0.97], D),
    p([0.89, 0.0, 0.89], [0.97, 0.9, 0.97], D),
];
const DESK: &[Part] = &[
    p([0.0, 0.92, 0.0], [1.0, 1.0, 1.0], M),
    p([0.0, 0.0, 0.05], [0.06, 0.92, 0.95], D),
    p([0.94, 0.0, 0.05], [1.0, 0.92, 0.95], D),
    p([0.06, 0.5, 0.0], [0.94, 0.92, 0.06], D),
];
const CHAIR: &[Part] = &[
    p([0.0, 0.45, 0.0], [1.0, 0.53, 1.0], M),
    p([0.0, 0.53, 0.0], [1.0, 1.0, 0.12], A),
    p([0.04, 0.0, 0.04], [0.14, 0.45, 0.14], D),
    p([0.86, 0.0, 0.04], [0.96, 0.45, 0.14], D),
    p([0.04, 0.0, 0.86], [0.14, 0.45, 0.96], D),
    p([0.86, 0.0, 0.86], [0.96, 0.45, 0.96], D),
];
const STOOL: &[Part] = &[
    p([0.0, 0.88, 0.0], [1.0, 1.0, 1.0], M),
    p([0.1, 0.0, 0.1], [0.22, 0.88, 0.22], D),
    p([0.78, 0.0, 0.1], [0.9, 0.88, 0.22], D),
    p([0.1, 0.0, 0.78], [0.22, 0.88, 0.9], D),
    p([0.78, 0.0, 0.78], [0.9, 0.88, 0.9], D),
];
const SOFA: &[Part] = &[
    p([0.0, 0.08, 0.0], [1.0, 0.45, 1.0], M),
    p([0.0, 0.45, 0.0], [1.0, 1.0, 0.28], M),
    p([0.0, 0.45, 0.28], [0.12, 0.68, 1.0], D),
    p([0.88, 0.45, 0.28], [1.0, 0.68, 1.0], D),
    p([0.12, 0.45, 0.28], [0.88, 0.52, 1.0], A),
    p([0.02, 0.0, 0.02], [0.08, 0.08, 0.08], D),
    p([0.92, 0.0, 0.92], [0.98, 0.08, 0.98], D),
    p([0.92, 0.0, 0.02], [0.98, 0.08, 0.08], D),
    p([0.02, 0.0, 0.92], [0.08, 0.08, 0.98], D),
];
const BED: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.3, 1.0], D),
    p([0.02, 0.3, 0.02], [0.98, 0.5, 0.98], A),
    p([0.0, 0.0, 0.0], [1.0, 1.0, 0.06], M),
    p([0.08, 0.5, 0.07], [0.92, 0.56, 0.3], M),
];
const CABINET: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 1.0, 0.96], M),
    p([0.05, 0.7, 0.96], [0.95, 0.74, 1.0], D),
    p([0.05, 0.4, 0.96], [0.95, 0.44, 1.0], D),
    p([0.05, 0.1, 0.96], [0.95, 0.14, 1.0], D),
];
const COUNTER: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.93, 0.95], M),
    p([0.0, 0.93, 0.0], [1.0, 1.0, 1.0], A),
    p([0.0, 0.0, 0.95], [1.0, 0.06, 1.0], D),
];
const SHELVES: &[Part] = &[
    p([0.0, 0.0, 0.0], [0.06, 1.0, 1.0], M),
    p([0.94, 0.0, 0.0], [1.0, 1.0, 1.0], M),
    p([0.0, 0.0, 0.0], [1.0, 1.0, 0.05], D),
    p([0.06, 0.0, 0.0], [0.94, 0.05, 1.0], M),
    p([0.06, 0.33, 0.0], [0.94, 0.37, 1.0], M),
    p([0.06, 0.64, 0.0], [0.94, 0.68, 1.0], M),
    p([0.0, 0.95, 0.0], [1.0, 1.0, 1.0], M),
];
const FRIDGE: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 1.0, 0.95], M),
    p([0.0, 0.62, 0.95], [1.0, 1.0, 1.0], A),
    p([0.0, 0.0, 0.95], [1.0, 0.6, 1.0], A),
    p([0.85, 0.3, 0.98], [0.92, 0.9, 1.0], D),
];
const APPLIANCE: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 1.0, 0.95], M),
    p([0.2, 0.2, 0.95], [0.8, 0.75, 1.0], A),
    p([0.0, 0.85, 0.95], [1.0, 1.0, 1.0], D),
];
const MICROWAVE: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 1.0, 0.95], M),
    p([0.05, 0.1, 0.95], [0.7, 0.9, 1.0], A),
    p([0.75, 0.1, 0.95], [0.95, 0.9, 1.0], D),
];
const TOILET: &[Part] = &[
    p([0.25, 0.0, 0.3], [0.75, 0.4, 0.9], M),
    p([0.1, 0.4, 0.25], [0.9, 0.5, 1.0], M),
    p([0.05, 0.4, 0.0], [0.95, 1.0, 0.25], A),
];
const SINK: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.85, 1.0], M),
    p([0.1, 0.85, 0.1], [0.9, 0.9, 0.9], A),
    p([0.0, 0.85, 0.0], [1.0, 1.0, 0.1], M),
    p([0.0, 0.85, 0.9], [1.0, 1.0, 1.0], M),
];
const FLOOR_LAMP: &[Part] = &[
    p([0.25, 0.0, 0.25], [0.75, 0.04, 0.75], D),
    p([0.46, 0.04, 0.46], [0.54, 0.75, 0.54], D),
    p([0.05, 0.75, 0.05], [0.95, 1.0, 0.95], A),
];
const SCREEN: &[Part] = &[
    p([0.0, 0.15, 0.3], [1.0, 1.0, 0.7], D),
    p([0.04, 0.2, 0.7], [0.96, 0.96, 0.75], A),
    p([0.35, 0.0, 0.2], [0.65, 0.15, 0.8], D),
];
const LAPTOP: &[Part] = &[
    p([0.0, 0.0, 0.2], [1.0, 0.1, 1.0], M),
    p([0.0, 0.1, 0.1], [1.0, 1.0, 0.2], D),
    p([0.05, 0.15, 0.2], [0.95, 0.95, 0.22], A),
];
const PLANT: &[Part] = &[
    p([0.25, 0.0, 0.25], [0.75, 0.35, 0.75], M),
    p([0.0, 0.35, 0.0], [1.0, 1.0, 1.0], A),
];
const FRAME: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 1.0, 0.6], D),
    p([0.08, 0.08, 0.6], [0.92, 0.92, 1.0], A),
];
const WINDOW: &[Part] = &[
    p([0.0, 0.0, 0.3], [1.0, 0.06, 0.7], M),
    p([0.0, 0.94, 0.3], [1.0, 1.0, 0.7], M),
    p([0.0, 0.0, 0.3], [0.05, 1.0, 0.7], M),
    p([0.95, 0.0, 0.3], [1.0, 1.0, 0.7], M),
    p([0.47, 0.0, 0.3], [0.53, 1.0, 0.7], M),
    p([0.05, 0.06, 0.45], [0.95, 0.94, 0.55], A),
];
const DOORFRAME: &[Part] = &[
    p([0.0, 0.0, 0.0], [0.06, 1.0, 1.0], M),
    p([0.94, 0.0, 0.0], [1.0, 1.0, 1.0], M),
    p([0.0, 0.95, 0.0], [1.0, 1.0, 1.0], M),
];
const DOORWAY: &[Part] = &[
    p([0.0, 0.0, 0.0], [0.1, 1.0, 1.0], D),
    p([0.9, 0.0, 0.0], [1.0, 1.0, 1.0], D),
    p([0.0, 0.92, 0.0], [1.0, 1.0, 1.0], D),
    p([0.1, 0.0, 0.0], [0.14, 0.92, 1.0], A),
];
const BLINDS: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.12, 1.0], M),
    p([0.0, 0.22, 0.0], [1.0, 0.34, 1.0], M),
    p([0.0, 0.44, 0.0], [1.0, 0.56, 1.0], M),
    p([0.0, 0.66, 0.0], [1.0, 0.78, 1.0], M),
    p([0.0, 0.88, 0.0], [1.0, 1.0, 1.0], D),
];
const BOTTLE: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.7, 1.0], M),
    p([0.3, 0.7, 0.3], [0.7, 1.0, 0.7], A),
];
const MUG: &[Part] = &[
    p([0.0, 0.0, 0.0], [0.75, 1.0, 1.0], M),
    p([0.75, 0.25, 0.35], [1.0, 0.75, 0.65], D),
];
const POT: &[Part] = &[
    p([0.15, 0.0, 0.0], [0.85, 0.8, 1.0], M),
    p([0.0, 0.6, 0.4], [0.15, 0.7, 0.6], D),
    p([0.85, 0.6, 0.4], [1.0, 0.7, 0.6], D),
];
const PAN: &[Part] = &[
    p([0.0, 0.0, 0.0], [0.6, 1.0, 1.0], M),
    p([0.6, 0.6, 0.4], [1.0, 0.8, 0.6], D),
];
const UTENSIL: &[Part] = &[
    p([0.0, 0.0, 0.0], [0.62, 1.0, 1.0], M),
    p([0.62, 0.0, 0.0], [1.0, 1.0, 1.0], A),
];
const FAUCET: &[Part] = &[
    p([0.35, 0.0, 0.0], [0.65, 1.0, 0.3], M),
    p([0.35, 0.75, 0.0], [0.65, 1.0, 1.0], M),
];
const SHOWER_HEAD: &[Part] = &[
    p([0.3, 0.3, 0.0], [0.7, 0.7, 0.5], D),
    p([0.0, 0.0, 0.5], [1.0, 1.0, 1.0], M),
];
const HOLDER: &[Part] = &[
    p([0.0, 0.0, 0.0], [0.1, 1.0, 0.5], D),
    p([0.9, 0.0, 0.0], [1.0, 1.0, 0.5], D),
    p([0.0, 0.4, 0.5], [1.0, 0.6, 1.0], M),
];
const STATUE: &[Part] = &[
    p([0.1, 0.0, 0.1], [0.9, 0.15, 0.9], D),
    p([0.3, 0.15, 0.3], [0.7, 0.8, 0.7], M),
    p([0.25, 0.8, 0.25], [0.75, 1.0, 0.75], M),
];
const VASE: &[Part] = &[
    p([0.15, 0.0, 0.15], [0.85, 0.65, 0.85], M),
    p([0.3, 0.65, 0.3], [0.7, 1.0, 0.7], A),
];
const CANDLE: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.85, 1.0], M),
    p([0.4, 0.85, 0.4], [0.6, 1.0, 0.6], A),
];
const BAT: &[Part] = &[
    p([0.3, 0.0, 0.3], [0.7, 0.4, 0.7], D),
    p([0.0, 0.4, 0.0], [1.0, 1.0, 1.0], M),
];
const RACKET: &[Part] = &[
    p([0.4, 0.0, 0.3], [0.6, 0.35, 0.7], D),
    p([0.0, 0.35, 0.0], [1.0, 1.0, 1.0], A),
];
const DUMBBELL: &[Part] = &[
    p([0.0, 0.0, 0.0], [0.25, 1.0, 1.0], D),
    p([0.75, 0.0, 0.0], [1.0, 1.0, 1.0], D),
    p([0.25, 0.35, 0.35], [0.75, 0.65, 0.65], M),
];
const BOOTS: &[Part] = &[
    p([0.0, 0.0, 0.0], [0.45, 0.2, 1.0], M),
    p([0.0, 0.2, 0.0], [0.45, 1.0, 0.4], M),
    p([0.55, 0.0, 0.0], [1.0, 0.2, 1.0], M),
    p([0.55, 0.2, 0.0], [1.0, 1.0, 0.4], M),
];
const CURTAIN: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.95, 1.0], M),
    p([0.0, 0.95, 0.0], [1.0, 1.0, 1.0], D),
];
const CART: &[Part] = &[
    p([0.0, 0.1, 0.0], [1.0, 0.16, 1.0], M),
    p([0.0, 0.5, 0.0], [1.0, 0.56, 1.0], M),
    p([0.0, 0.9, 0.0], [1.0, 1.0, 1.0], M),
    p([0.0, 0.0, 0.0], [0.06, 1.0, 0.06], D),
    p([0.94, 0.0, 0.0], [1.0, 1.0, 0.06], D),
    p([0.0, 0.0, 0.94], [0.06, 1.0, 1.0], D),
    p([0.94, 0.0, 0.94], [1.0, 1.0, 1.0], D),
];
const HAMPER: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.92, 1.0], M),
    p([0.05, 0.92, 0.05], [0.95, 1.0, 0.95], A),
];
const GARBAGE: &[Part] = &[
    p([0.05, 0.0, 0.05], [0.95, 0.9, 0.95], M),
    p([0.0, 0.9, 0.0], [1.0, 1.0, 1.0], D),
];
const DOG_BED: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.3, 1.0], A),
    p([0.0, 0.0, 0.0], [1.0, 1.0, 0.15], M),
    p([0.0, 0.0, 0.0], [0.12, 1.0, 1.0], M),
    p([0.88, 0.0, 0.0], [1.0, 1.0, 1.0], M),
];
const TEDDY: &[Part] = &[
    p([0.15, 0.0, 0.15], [0.85, 0.6, 0.85], M),
    p([0.25, 0.6, 0.25], [0.75, 1.0, 0.75], M),
    p([0.2, 0.88, 0.35], [0.35, 1.0, 0.5], D),
    p([0.65, 0.88, 0.35], [0.8, 1.0, 0.5], D),
];
const BOOK: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], M),
    p([0.03, 0.03, 0.9], [0.97, 0.97, 1.0], A),
];
const EGG_LIKE: &[Part] = &[
    p([0.1, 0.0, 0.1], [0.9, 0.85, 0.9], M),
    p([0.0, 0.15, 0.0], [1.0, 0.7, 1.0], M),
    p([0.45, 0.85, 0.45], [0.55, 1.0, 0.55], A),
];
const SWITCH: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 1.0, 0.6], M),
    p([0.35, 0.3, 0.6], [0.65, 0.7, 1.0], A),
];
const PILLOW: &[Part] = &[
    p([0.0, 0.15, 0.0], [1.0, 0.85, 1.0], M),
    p([0.08, 0.0, 0.08], [0.92, 1.0, 0.92], M),
];
const ROLL: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], M),
    p([0.35, 0.35, 0.98], [0.65, 0.65, 1.0], D),
];
const TOASTER: &[Part] = &[
    p([0.0, 0.0, 0.0], [1.0, 0.95, 1.0], M),
    p([0.15, 0.95, 0.2], [0.45, 1.0, 0.8], D),
    p([0.55, 0.95, 0.2], [0.85, 1.0, 0.8], D),
];
const KETTLE: &[Part] = &[
    p([0.1, 0.0, 0.1], [0.8, 0.8, 0.9], M),
    p([0.8, 0.3, 0.4], [1.0, 0.7, 0.6], D),
    p([0.3, 0.8, 0.3], [0.6, 1.0, 0.7], D),
    p([0.0, 0.5, 0.45], [0.1, 0.6, 0.55], D),
];

/// The parts of `t`.
pub fn parts(t: ObjectType) -> &'static [Part] {
    use ObjectType::*;
    match t {
        DiningTable | CoffeeTable | SideTable => TABLE,
        Desk => DESK,
        Chair => CHAIR,
        Stool | Footstool | Ottoman => STOOL,
        Sofa | ArmChair => SOFA,
        Bed => BED,
        Dresser | TVStand | Safe => CABINET,
        CounterTop => COUNTER,
        ShelvingUnit => SHELVES,
        Fridge => FRIDGE,
        WashingMachine | ClothesDryer | CoffeeMachine => APPLIANCE,
        Microwave => MICROWAVE,
        Toilet => TOILET,
        Sink => SINK,
        FloorLamp | DeskLamp => FLOOR_LAMP,
        Television | Desktop => SCREEN,
        Laptop => LAPTOP,
        HousePlant => PLANT,
        Painting => FRAME,
        Window => WINDOW,
        Doorframe => DOORFRAME,
        Doorway => DOORWAY,
        Blinds => BLINDS,
        Bottle | WineBottle | SoapBottle | SprayBottle | PepperShaker | SaltShaker => BOTTLE,
        Mug | Cup | WateringCan => MUG,
        Pot | Bowl => POT,
        Pan => PAN,
        Spatula | Ladle | Knife | ButterKnife | Fork | Spoon | Pen | Pencil | ScrubBrush
        | Plunger => UTENSIL,
        Faucet => FAUCET,
        ShowerHead => SHOWER_HEAD,
        TowelHolder | HandTowelHolder | ToiletPaperHanger => HOLDER,
        Statue => STATUE,
        Vase => VASE,
        Candle => CANDLE,
        BaseballBat => BAT,
        TennisRacket => RACKET,
        Dumbbell => DUMBBELL,
        Boots => BOOTS,
        ShowerCurtain | Towel | HandTowel | Cloth => CURTAIN,
        Cart => CART,
        LaundryHamper => HAMPER,
        GarbageCan => GARBAGE,
        DogBed => DOG_BED,
        TeddyBear => TEDDY,
        Book | Newspaper | CD | CreditCard => BOOK,
        Apple | Tomato | Potato | Egg | Lettuce | BasketBall => EGG_LIKE,
        LightSwitch => SWITCH,
        Pillow => PILLOW,
        ToiletPaper | PaperTowelRoll => ROLL,
        Toaster => TOASTER,
        Kettle => KETTLE,
        _ => BOX,
    }
}

/// The main and accent colours of a type. Hues are spread by the golden ratio over the
/// vocabulary so no two types share a colour; a few types keep their everyday colour.
pub fn colors(t: ObjectType) -> ([u8; 3], [u8; 3]) {
    use ObjectType::*;
    let fixed = match t {
        HousePlant => Some(([150, 95, 60], [50, 140, 60])),
        Lettuce => Some(([110, 190, 70], [60, 120, 40])),
        Apple => Some(([200, 30, 35], [90, 60, 20])),
        Tomato => Some(([235, 70, 40], [40, 120, 40])),
        Egg => Some(([240, 232, 210], [220, 210, 190])),
        Window => Some(([235, 235, 235], [170, 210, 240])),
        Television | Desktop => Some(([30, 30, 35], [40, 60, 110])),
        Fridge => Some(([215, 220, 225], [200, 205, 212])),
        Toilet | Sink => Some(([245, 245, 248], [200, 225, 235])),
        Bed => Some(([120, 85, 60], [235, 235, 240])),
        _ => None,
    };
    if let Some(c) = fixed {
        return c;
    }
    let i = t.index() as f32;
    let hue = (i * 0.618_034).fract();
    let sat = [0.55, 0.75, 0.4][t.index() % 3];
    let val = [0.85, 0.65, 0.95, 0.75][t.index() % 4];
    let main = hsv(hue, sat, val);
    let accent = hsv((hue + 0.5).fract(), 0.5, 0.9);
    (main, accent)
}

/// HSV (all in `[0, 1]`) to RGB.
pub fn hsv(h: f32, s: f32, v: f32) -> [u8; 3] {
    let h6 = h * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h6 % 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    let q = |u: f32| ((u + m) * 255.0).round().clamp(0.0, 255.0) as u8;
    [q(r), q(g), q(b)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_stay_in_the_unit_cube_and_colours_differ() {
        let mut seen = std::collections::HashSet::new();
        for t in ObjectType::ALL {
            for part in parts(t) {
                for k in 0..3 {
                    assert!(
                        part.min[k] >= 0.0 && part.max[k] <= 1.0 && part.min[k] < part.max[k],
                        "{t}"
                    );
                }
            }
            seen.insert(colors(t).0);
        }
        assert!(
            seen.len() >= 100,
            "only {} distinct main colours",
            seen.len()
        );
    }
}
