//! The named built-in environments: each robot of the embedded default lives in one.
//!
//! Environments differ in *visual style* ([`Style`]: palette, textures, lighting,
//! time of day, weather noise) and in *scene statistics* ([`SceneStats`]: road
//! curvature, road width, traffic, pedestrians, buildings vs vegetation). Each also
//! makes one situation rare that is common elsewhere, so a robot's own data lacks
//! what a peer has (paper, Table IV):
//!
//! | name | style | rare here | common here |
//! |---|---|---|---|
//! | `suburb` | sunny noon, houses and gardens | obstacles | gentle and sharp turns |
//! | `downtown` | overcast, tall grey blocks | turns (roads are straight; the rare corner is tight) | dense traffic, obstacles, pedestrians |
//! | `mountain` | dusk, fog, forest, no sidewalks | obstacles (hardly a stopped car), straight road, buildings, pedestrians | sharp turns |
//! | `harbour` | rainy night, headlights, warehouses, trucks | sharp turns, pedestrians | obstacles, wide lanes |
//!
//! Style and statistics differ on every axis a camera policy can latch onto
//! (sky and asphalt colour, brightness, noise, what stands beside the road, lane
//! width), so a policy trained in one environment meets a shifted input
//! distribution in another. `cargo run --release -p parl-sim --example
//! island_gap` measures it with a camera-only linear policy (train on one
//! environment's data, test on every balanced evaluation set).

use serde::Serialize;

use crate::task::Task;

/// RGB colour in linear 0–255 floats (lighting is applied at render time).
pub type Rgb = [f32; 3];

/// How an environment looks.
#[derive(Debug, Clone, Serialize)]
pub struct Style {
    pub sky_zenith: Rgb,
    pub sky_horizon: Rgb,
    /// Cloud cover 0–1 (value noise blended into the sky).
    pub clouds: f32,
    pub cloud_color: Rgb,
    pub asphalt: Rgb,
    /// Asphalt texture contrast 0–1.
    pub asphalt_texture: f32,
    pub marking: Rgb,
    pub sidewalk: Rgb,
    pub curb: Rgb,
    pub terrain: Rgb,
    pub terrain_texture: f32,
    pub vegetation: Rgb,
    pub vegetation_dark: Rgb,
    pub trunk: Rgb,
    /// Pointed (pine) crowns instead of round ones.
    pub conifers: bool,
    pub buildings: Vec<Rgb>,
    pub window: Rgb,
    /// Whether windows are lit (night).
    pub lit_windows: bool,
    pub cars: Vec<Rgb>,
    pub pole: Rgb,
    pub sign: Rgb,
    /// Distant silhouette above the horizon: vegetation (forest) or buildings (skyline).
    pub skyline_buildings: bool,
    pub skyline: Rgb,
    /// Global light level multiplier (1 = noon).
    pub ambient: f32,
    /// Colour of the light (multiplies every lit colour).
    pub tint: Rgb,
    /// Headlight cone on the road (night).
    pub headlights: bool,
    pub fog: Rgb,
    /// Distance (m) at which fog covers 63 % of a colour.
    pub fog_distance: f32,
    /// Per-pixel sensor noise amplitude (0–255 units).
    pub noise: f32,
    /// Rain streak density 0–1.
    pub rain: f32,
}

/// What an environment's roads and roadsides contain.
#[derive(Debug, Clone, Serialize)]
pub struct SceneStats {
    /// Lane width (m); the road has two lanes in the driving direction.
    pub lane_width: f32,
    /// Sidewalk width (m) on both sides; 0 = gravel shoulder (terrain).
    pub sidewalk_width: f32,
    /// Probability that a road segment is a curve (else straight).
    pub curve_prob: f32,
    /// Probability that a curve is sharp (turn task) rather than gentle.
    pub sharp_prob: f32,
    /// Radius range of sharp curves (m).
    pub sharp_radius: (f32, f32),
    /// Radius range of gentle curves (m); always above the turn threshold radius.
    pub gentle_radius: (f32, f32),
    /// Length range of straight segments (m).
    pub straight_length: (f32, f32),
    /// Stopped cars in the ego lane per 100 m (obstacle task).
    pub obstacles_per_100m: f32,
    /// Companion cars driving with the ego (traffic density).
    pub traffic_cars: usize,
    /// Fraction of vehicles that are trucks / buses.
    pub truck_fraction: f32,
    pub bus_fraction: f32,
    /// Pedestrians per 100 m of roadside (both sides).
    pub pedestrians_per_100m: f32,
    /// Fraction of roadside occupied by buildings.
    pub building_fraction: f32,
    /// Building height range (m).
    pub building_height: (f32, f32),
    /// Distance from the road edge to the façades (m).
    pub building_setback: (f32, f32),
    /// Trees per 100 m of roadside (both sides).
    pub trees_per_100m: f32,
    /// Poles per 100 m (street lights), signs and traffic lights per 100 m.
    pub poles_per_100m: f32,
    pub signs_per_100m: f32,
    pub traffic_lights_per_100m: f32,
    /// Ego speed (m/s).
    pub speed: f32,
}

/// A named environment: style plus statistics.
#[derive(Debug, Clone, Serialize)]
pub struct Environment {
    pub name: &'static str,
    pub description: &'static str,
    /// Which situation is rare here (for people reading `sim list`).
    pub rare: &'static str,
    /// The task types this environment's own recording is short of, while
    /// peers see them often: its data island's gap.
    pub rare_tasks: &'static [Task],
    pub style: Style,
    pub stats: SceneStats,
}

/// Names of the built-in environments, in a stable order.
pub const ENVIRONMENT_NAMES: [&str; 4] = ["suburb", "downtown", "mountain", "harbour"];

/// All built-in environments.
pub fn all() -> Vec<Environment> {
    vec![suburb(), downtown(), mountain(), harbour()]
}

/// The built-in environment with this name.
pub fn by_name(name: &str) -> Option<Environment> {
    all().into_iter().find(|e| e.name == name)
}

fn suburb() -> Environment {
    Environment {
        name: "suburb",
        description: "sunny noon in a green suburb: detached houses, gardens, trees",
        rare: "obstacles",
        rare_tasks: &[Task::Obstacle],
        style: Style {
            sky_zenith: [60.0, 120.0, 220.0],
            sky_horizon: [175.0, 210.0, 245.0],
            clouds: 0.25,
            cloud_color: [250.0, 250.0, 255.0],
            asphalt: [92.0, 92.0, 98.0],
            asphalt_texture: 0.12,
            marking: [245.0, 245.0, 240.0],
            sidewalk: [190.0, 185.0, 175.0],
            curb: [150.0, 150.0, 150.0],
            terrain: [95.0, 160.0, 60.0],
            terrain_texture: 0.25,
            vegetation: [55.0, 125.0, 40.0],
            vegetation_dark: [30.0, 80.0, 25.0],
            trunk: [90.0, 60.0, 35.0],
            conifers: false,
            buildings: vec![
                [225.0, 215.0, 190.0],
                [200.0, 120.0, 90.0],
                [240.0, 240.0, 235.0],
                [180.0, 190.0, 205.0],
            ],
            window: [70.0, 90.0, 120.0],
            lit_windows: false,
            cars: vec![
                [200.0, 30.0, 30.0],
                [30.0, 60.0, 170.0],
                [230.0, 230.0, 230.0],
                [40.0, 40.0, 45.0],
                [190.0, 160.0, 40.0],
            ],
            pole: [130.0, 130.0, 135.0],
            sign: [30.0, 90.0, 200.0],
            skyline_buildings: false,
            skyline: [70.0, 120.0, 70.0],
            ambient: 1.0,
            tint: [1.0, 1.0, 0.97],
            headlights: false,
            fog: [190.0, 210.0, 235.0],
            fog_distance: 250.0,
            noise: 3.0,
            rain: 0.0,
        },
        stats: SceneStats {
            lane_width: 3.5,
            sidewalk_width: 2.0,
            curve_prob: 0.6,
            sharp_prob: 0.5,
            sharp_radius: (25.0, 45.0),
            gentle_radius: (90.0, 180.0),
            straight_length: (25.0, 70.0),
            obstacles_per_100m: 0.08,
            traffic_cars: 2,
            truck_fraction: 0.05,
            bus_fraction: 0.0,
            pedestrians_per_100m: 3.0,
            building_fraction: 0.45,
            building_height: (5.0, 9.0),
            building_setback: (4.0, 8.0),
            trees_per_100m: 10.0,
            poles_per_100m: 2.0,
            signs_per_100m: 1.0,
            traffic_lights_per_100m: 0.0,
            speed: 8.0,
        },
    }
}

fn downtown() -> Environment {
    Environment {
        name: "downtown",
        description: "overcast city centre: tall grey blocks, buses, crowds, straight avenues",
        rare: "turns",
        rare_tasks: &[Task::Turn],
        style: Style {
            sky_zenith: [150.0, 155.0, 165.0],
            sky_horizon: [200.0, 200.0, 205.0],
            clouds: 0.8,
            cloud_color: [175.0, 175.0, 180.0],
            asphalt: [70.0, 68.0, 70.0],
            asphalt_texture: 0.2,
            marking: [225.0, 215.0, 150.0],
            sidewalk: [150.0, 145.0, 145.0],
            curb: [120.0, 120.0, 120.0],
            terrain: [110.0, 120.0, 80.0],
            terrain_texture: 0.2,
            vegetation: [70.0, 110.0, 55.0],
            vegetation_dark: [45.0, 75.0, 40.0],
            trunk: [70.0, 55.0, 45.0],
            conifers: false,
            buildings: vec![
                [120.0, 120.0, 125.0],
                [160.0, 150.0, 135.0],
                [95.0, 105.0, 120.0],
                [140.0, 90.0, 75.0],
            ],
            window: [40.0, 50.0, 65.0],
            lit_windows: false,
            cars: vec![
                [180.0, 180.0, 185.0],
                [30.0, 30.0, 35.0],
                [220.0, 200.0, 40.0],
                [120.0, 20.0, 25.0],
                [70.0, 90.0, 110.0],
            ],
            pole: [60.0, 65.0, 70.0],
            sign: [200.0, 40.0, 40.0],
            skyline_buildings: true,
            skyline: [135.0, 140.0, 150.0],
            ambient: 0.85,
            tint: [0.95, 0.97, 1.0],
            headlights: false,
            fog: [185.0, 185.0, 190.0],
            fog_distance: 120.0,
            noise: 5.0,
            rain: 0.0,
        },
        stats: SceneStats {
            lane_width: 3.2,
            sidewalk_width: 3.0,
            curve_prob: 0.15,
            sharp_prob: 0.05,
            sharp_radius: (14.0, 20.0),
            gentle_radius: (150.0, 300.0),
            straight_length: (80.0, 200.0),
            obstacles_per_100m: 0.9,
            traffic_cars: 7,
            truck_fraction: 0.1,
            bus_fraction: 0.2,
            pedestrians_per_100m: 14.0,
            building_fraction: 0.95,
            building_height: (12.0, 30.0),
            building_setback: (0.5, 1.5),
            trees_per_100m: 2.0,
            poles_per_100m: 4.0,
            signs_per_100m: 2.5,
            traffic_lights_per_100m: 1.5,
            speed: 7.0,
        },
    }
}

fn mountain() -> Environment {
    Environment {
        name: "mountain",
        description: "forest road at dusk in the hills: fog, pines, gravel shoulders, hairpins",
        rare: "obstacles, straight road",
        rare_tasks: &[Task::Obstacle],
        style: Style {
            sky_zenith: [70.0, 60.0, 120.0],
            sky_horizon: [240.0, 150.0, 90.0],
            clouds: 0.35,
            cloud_color: [200.0, 110.0, 110.0],
            asphalt: [80.0, 72.0, 70.0],
            asphalt_texture: 0.15,
            marking: [230.0, 220.0, 200.0],
            sidewalk: [140.0, 120.0, 100.0],
            curb: [110.0, 100.0, 90.0],
            terrain: [130.0, 105.0, 70.0],
            terrain_texture: 0.35,
            vegetation: [40.0, 80.0, 45.0],
            vegetation_dark: [20.0, 45.0, 30.0],
            trunk: [60.0, 40.0, 30.0],
            conifers: true,
            buildings: vec![[150.0, 110.0, 80.0]],
            window: [60.0, 50.0, 40.0],
            lit_windows: false,
            cars: vec![
                [220.0, 220.0, 215.0],
                [150.0, 30.0, 30.0],
                [40.0, 70.0, 40.0],
            ],
            pole: [110.0, 90.0, 70.0],
            sign: [230.0, 180.0, 20.0],
            skyline_buildings: false,
            skyline: [50.0, 55.0, 80.0],
            ambient: 0.75,
            tint: [1.05, 0.85, 0.75],
            headlights: false,
            fog: [200.0, 140.0, 120.0],
            fog_distance: 70.0,
            noise: 4.0,
            rain: 0.0,
        },
        stats: SceneStats {
            lane_width: 3.0,
            sidewalk_width: 0.0,
            curve_prob: 0.9,
            sharp_prob: 0.75,
            sharp_radius: (14.0, 30.0),
            gentle_radius: (70.0, 120.0),
            straight_length: (10.0, 30.0),
            obstacles_per_100m: 0.03,
            traffic_cars: 1,
            truck_fraction: 0.0,
            bus_fraction: 0.0,
            pedestrians_per_100m: 0.4,
            building_fraction: 0.02,
            building_height: (4.0, 6.0),
            building_setback: (5.0, 10.0),
            trees_per_100m: 30.0,
            poles_per_100m: 0.5,
            signs_per_100m: 2.0,
            traffic_lights_per_100m: 0.0,
            speed: 7.0,
        },
    }
}

fn harbour() -> Environment {
    Environment {
        name: "harbour",
        description: "rainy night in the port: headlights, warehouses, trucks, wide lanes",
        rare: "sharp turns, pedestrians",
        rare_tasks: &[Task::Turn],
        style: Style {
            sky_zenith: [10.0, 12.0, 25.0],
            sky_horizon: [45.0, 45.0, 60.0],
            clouds: 0.6,
            cloud_color: [40.0, 40.0, 50.0],
            asphalt: [55.0, 55.0, 62.0],
            asphalt_texture: 0.3,
            marking: [240.0, 240.0, 240.0],
            sidewalk: [95.0, 95.0, 100.0],
            curb: [80.0, 80.0, 85.0],
            terrain: [70.0, 75.0, 60.0],
            terrain_texture: 0.3,
            vegetation: [45.0, 70.0, 45.0],
            vegetation_dark: [25.0, 40.0, 28.0],
            trunk: [50.0, 40.0, 35.0],
            conifers: false,
            buildings: vec![
                [120.0, 60.0, 50.0],
                [60.0, 100.0, 130.0],
                [150.0, 150.0, 140.0],
                [90.0, 120.0, 80.0],
            ],
            window: [255.0, 210.0, 120.0],
            lit_windows: true,
            cars: vec![
                [200.0, 200.0, 200.0],
                [180.0, 40.0, 30.0],
                [40.0, 40.0, 120.0],
            ],
            pole: [90.0, 90.0, 95.0],
            sign: [40.0, 160.0, 70.0],
            skyline_buildings: true,
            skyline: [25.0, 25.0, 35.0],
            ambient: 0.45,
            tint: [0.9, 0.95, 1.1],
            headlights: true,
            fog: [35.0, 35.0, 45.0],
            fog_distance: 55.0,
            noise: 9.0,
            rain: 0.5,
        },
        stats: SceneStats {
            lane_width: 4.0,
            sidewalk_width: 1.5,
            curve_prob: 0.4,
            sharp_prob: 0.08,
            sharp_radius: (35.0, 50.0),
            gentle_radius: (80.0, 160.0),
            straight_length: (40.0, 100.0),
            obstacles_per_100m: 1.1,
            traffic_cars: 3,
            truck_fraction: 0.55,
            bus_fraction: 0.0,
            pedestrians_per_100m: 0.5,
            building_fraction: 0.7,
            building_height: (7.0, 12.0),
            building_setback: (3.0, 7.0),
            trees_per_100m: 1.0,
            poles_per_100m: 3.0,
            signs_per_100m: 1.0,
            traffic_lights_per_100m: 0.0,
            speed: 8.0,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_resolvable() {
        let envs = all();
        assert!(envs.len() >= 4);
        for (env, name) in envs.iter().zip(ENVIRONMENT_NAMES) {
            assert_eq!(env.name, name);
            assert!(by_name(name).is_some());
        }
        assert!(by_name("atlantis").is_none());
    }

    #[test]
    fn each_environment_lacks_something_others_have() {
        let envs = all();
        let max_by = |f: &dyn Fn(&SceneStats) -> f32| {
            envs.iter().map(|e| f(&e.stats)).fold(0.0f32, f32::max)
        };
        let sharp = |s: &SceneStats| s.curve_prob * s.sharp_prob;
        let suburb = &by_name("suburb").expect("suburb").stats;
        let downtown = &by_name("downtown").expect("downtown").stats;
        let mountain = &by_name("mountain").expect("mountain").stats;
        assert!(suburb.obstacles_per_100m * 5.0 < max_by(&|s| s.obstacles_per_100m));
        assert!(sharp(downtown) * 20.0 < max_by(&sharp));
        assert!(mountain.straight_length.1 * 3.0 < max_by(&|s| s.straight_length.1));
        assert!(mountain.obstacles_per_100m * 5.0 < max_by(&|s| s.obstacles_per_100m));
        // The rare task types are the ones the statistics make rare.
        let rare = |name: &str| by_name(name).expect("built-in").rare_tasks;
        assert_eq!(rare("suburb"), [Task::Obstacle]);
        assert_eq!(rare("downtown"), [Task::Turn]);
        assert_eq!(rare("mountain"), [Task::Obstacle]);
    }
}
