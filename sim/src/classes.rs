//! The one class table of PARL (design: "Data").
//!
//! Semantic maps hold Cityscapes *train ids* 0–18 (names and colours exactly as in
//! `cityscapesScripts/helpers/labels.py`), followed by the classes our world needs
//! that Cityscapes lacks (lane marking = 19). [`IGNORE`] (255) marks void pixels.
//! The server validates uploaded map bundles against [`is_valid`], and the DAT
//! generator's one-hot input has [`NUM_CLASSES`] channels, so ids are stable:
//! new classes may only be appended.
//!
//! | id | name | colour (RGB) | thing | Cityscapes labelId |
//! |---|---|---|---|---|
//! | 0 | road | 128, 64, 128 | | 7 |
//! | 1 | sidewalk | 244, 35, 232 | | 8 |
//! | 2 | building | 70, 70, 70 | | 11 |
//! | 3 | wall | 102, 102, 156 | | 12 |
//! | 4 | fence | 190, 153, 153 | | 13 |
//! | 5 | pole | 153, 153, 153 | | 17 |
//! | 6 | traffic light | 250, 170, 30 | | 19 |
//! | 7 | traffic sign | 220, 220, 0 | | 20 |
//! | 8 | vegetation | 107, 142, 35 | | 21 |
//! | 9 | terrain | 152, 251, 152 | | 22 |
//! | 10 | sky | 70, 130, 180 | | 23 |
//! | 11 | person | 220, 20, 60 | yes | 24 |
//! | 12 | rider | 255, 0, 0 | yes | 25 |
//! | 13 | car | 0, 0, 142 | yes | 26 |
//! | 14 | truck | 0, 0, 70 | yes | 27 |
//! | 15 | bus | 0, 60, 100 | yes | 28 |
//! | 16 | train | 0, 80, 100 | yes | 31 |
//! | 17 | motorcycle | 0, 0, 230 | yes | 32 |
//! | 18 | bicycle | 119, 11, 32 | yes | 33 |
//! | 19 | lane marking | 255, 255, 255 | | — (ours) |
//! | 255 | ignore / void | 0, 0, 0 | | all other labelIds |
//!
//! The world renders road, sidewalk, building, pole, traffic light, traffic
//! sign, vegetation, terrain, sky, person, car, truck, bus and lane marking;
//! the other ids arrive with Cityscapes data.
//!
//! Instance maps use the Cityscapes encoding `class_id * 1000 + k` (k = 0, 1, …
//! per frame), but with our *train* id as `class_id`, so `instance / 1000` is
//! always the pixel's semantic class. Stuff pixels carry instance 0 (no thing
//! class has id 0, so 0 is never a valid thing instance).

use serde::Serialize;

/// One row of the class table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct ClassInfo {
    /// Train id stored in semantic maps.
    pub id: u8,
    /// Cityscapes name (or ours for appended classes).
    pub name: &'static str,
    /// Palette colour (Cityscapes colour for Cityscapes classes).
    pub color: [u8; 3],
    /// Countable objects that get instance ids (Cityscapes `hasInstances`).
    pub is_thing: bool,
    /// Cityscapes `labelIds` value mapped onto this train id; `None` for our classes.
    pub cityscapes_label_id: Option<u8>,
}

pub const ROAD: u8 = 0;
pub const SIDEWALK: u8 = 1;
pub const BUILDING: u8 = 2;
pub const WALL: u8 = 3;
pub const FENCE: u8 = 4;
pub const POLE: u8 = 5;
pub const TRAFFIC_LIGHT: u8 = 6;
pub const TRAFFIC_SIGN: u8 = 7;
pub const VEGETATION: u8 = 8;
pub const TERRAIN: u8 = 9;
pub const SKY: u8 = 10;
pub const PERSON: u8 = 11;
pub const RIDER: u8 = 12;
pub const CAR: u8 = 13;
pub const TRUCK: u8 = 14;
pub const BUS: u8 = 15;
pub const TRAIN: u8 = 16;
pub const MOTORCYCLE: u8 = 17;
pub const BICYCLE: u8 = 18;
/// Painted lane markings (Cityscapes folds them into `road`).
pub const LANE_MARKING: u8 = 19;

/// Number of valid class ids (0..NUM_CLASSES); the one-hot channel count.
pub const NUM_CLASSES: usize = 20;
/// Void / ignore label in semantic maps.
pub const IGNORE: u8 = 255;
/// Instance id of stuff pixels.
pub const NO_INSTANCE: u16 = 0;
/// Multiplier of the Cityscapes instance encoding.
pub const INSTANCE_DIVISOR: u16 = 1000;

const fn c(
    id: u8,
    name: &'static str,
    color: [u8; 3],
    is_thing: bool,
    label: Option<u8>,
) -> ClassInfo {
    ClassInfo {
        id,
        name,
        color,
        is_thing,
        cityscapes_label_id: label,
    }
}

/// The table, indexed by id.
pub const CLASSES: [ClassInfo; NUM_CLASSES] = [
    c(ROAD, "road", [128, 64, 128], false, Some(7)),
    c(SIDEWALK, "sidewalk", [244, 35, 232], false, Some(8)),
    c(BUILDING, "building", [70, 70, 70], false, Some(11)),
    c(WALL, "wall", [102, 102, 156], false, Some(12)),
    c(FENCE, "fence", [190, 153, 153], false, Some(13)),
    c(POLE, "pole", [153, 153, 153], false, Some(17)),
    c(
        TRAFFIC_LIGHT,
        "traffic light",
        [250, 170, 30],
        false,
        Some(19),
    ),
    c(TRAFFIC_SIGN, "traffic sign", [220, 220, 0], false, Some(20)),
    c(VEGETATION, "vegetation", [107, 142, 35], false, Some(21)),
    c(TERRAIN, "terrain", [152, 251, 152], false, Some(22)),
    c(SKY, "sky", [70, 130, 180], false, Some(23)),
    c(PERSON, "person", [220, 20, 60], true, Some(24)),
    c(RIDER, "rider", [255, 0, 0], true, Some(25)),
    c(CAR, "car", [0, 0, 142], true, Some(26)),
    c(TRUCK, "truck", [0, 0, 70], true, Some(27)),
    c(BUS, "bus", [0, 60, 100], true, Some(28)),
    c(TRAIN, "train", [0, 80, 100], true, Some(31)),
    c(MOTORCYCLE, "motorcycle", [0, 0, 230], true, Some(32)),
    c(BICYCLE, "bicycle", [119, 11, 32], true, Some(33)),
    c(LANE_MARKING, "lane marking", [255, 255, 255], false, None),
];

/// Colour of [`IGNORE`] pixels in palette images.
pub const IGNORE_COLOR: [u8; 3] = [0, 0, 0];

/// The class with this id, `None` for ids outside the table (including [`IGNORE`]).
pub fn class(id: u8) -> Option<&'static ClassInfo> {
    CLASSES.get(id as usize)
}

/// Whether `id` may appear in a semantic map (a class or [`IGNORE`]).
pub fn is_valid(id: u8) -> bool {
    id == IGNORE || (id as usize) < NUM_CLASSES
}

/// Whether `id` is a thing class (gets instance ids).
pub fn is_thing(id: u8) -> bool {
    class(id).is_some_and(|c| c.is_thing)
}

/// The class with this name (exact Cityscapes spelling, e.g. `"traffic light"`).
pub fn class_by_name(name: &str) -> Option<&'static ClassInfo> {
    CLASSES.iter().find(|c| c.name == name)
}

/// Palette colour of a semantic id ([`IGNORE_COLOR`] for ignore and unknown ids).
pub fn color(id: u8) -> [u8; 3] {
    class(id).map_or(IGNORE_COLOR, |c| c.color)
}

/// Palette of all classes, indexed by id (for one-hot / colour conversions).
pub fn palette() -> [[u8; 3]; NUM_CLASSES] {
    CLASSES.map(|c| c.color)
}

/// Highest Cityscapes `labelIds` value (`bicycle`, 33).
pub const CITYSCAPES_MAX_LABEL_ID: u8 = 33;

/// Maps a Cityscapes `labelIds` value (0–33) to our train id ([`IGNORE`] for
/// Cityscapes' void and unused labels); `None` for values outside 0–33.
pub fn cityscapes_label_to_train(label_id: u8) -> Option<u8> {
    if label_id > CITYSCAPES_MAX_LABEL_ID {
        return None;
    }
    Some(
        CLASSES
            .iter()
            .find(|c| c.cityscapes_label_id == Some(label_id))
            .map_or(IGNORE, |c| c.id),
    )
}

/// Encodes instance `k` of thing class `class_id` (`class_id * 1000 + k`).
pub fn instance_id(class_id: u8, k: u16) -> u16 {
    debug_assert!(is_thing(class_id) && k < INSTANCE_DIVISOR);
    class_id as u16 * INSTANCE_DIVISOR + k
}

/// The class of an instance id, `None` for [`NO_INSTANCE`].
pub fn instance_class(instance: u16) -> Option<u8> {
    (instance != NO_INSTANCE).then_some((instance / INSTANCE_DIVISOR) as u8)
}

/// Whether an instance value is valid: 0, or a thing class times 1000 plus k.
pub fn is_valid_instance(instance: u16) -> bool {
    instance == NO_INSTANCE
        || (instance / INSTANCE_DIVISOR <= u8::MAX as u16
            && is_thing((instance / INSTANCE_DIVISOR) as u8))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_indices_and_names_unique() {
        for (i, c) in CLASSES.iter().enumerate() {
            assert_eq!(c.id as usize, i);
            assert_eq!(class_by_name(c.name).map(|c| c.id), Some(c.id));
        }
        assert!(class(IGNORE).is_none());
        assert_eq!(palette()[CAR as usize], [0, 0, 142]);
        assert!(is_valid(IGNORE) && !is_valid(NUM_CLASSES as u8));
    }

    #[test]
    fn cityscapes_label_ids_map_to_train_ids() {
        let pairs = [
            (7, ROAD),
            (8, SIDEWALK),
            (11, BUILDING),
            (17, POLE),
            (21, VEGETATION),
            (23, SKY),
            (24, PERSON),
            (26, CAR),
            (33, BICYCLE),
            (0, IGNORE),
            (29, IGNORE),
        ];
        for (label, train) in pairs {
            assert_eq!(
                cityscapes_label_to_train(label),
                Some(train),
                "label {label}"
            );
        }
        assert_eq!(cityscapes_label_to_train(34), None);
        // Lane marking has no Cityscapes label: it never comes out of the mapping.
        assert!((0..=33).all(|l| cityscapes_label_to_train(l) != Some(LANE_MARKING)));
    }

    #[test]
    fn things_are_person_to_bicycle() {
        let things: Vec<u8> = (0..NUM_CLASSES as u8).filter(|&c| is_thing(c)).collect();
        assert_eq!(things, (PERSON..=BICYCLE).collect::<Vec<_>>());
        assert_eq!(instance_id(CAR, 3), 13003);
        assert_eq!(instance_class(13003), Some(CAR));
        assert!(is_valid_instance(0) && is_valid_instance(11000));
        assert!(!is_valid_instance(ROAD as u16 * 1000 + 5) && !is_valid_instance(999));
    }
}
