use parl_sim::environments;
use parl_sim::frames::{Recorder, RecordingConfig};
use parl_sim::world::Task;
fn main() {
    let env = environments::by_name("downtown").unwrap();
    let cfg = RecordingConfig {
        height: 64,
        width: 128,
        side_views: 0.3,
        late_views: 0.8,
        ..RecordingConfig::default()
    };
    let mut rec = Recorder::new(&env, 2, cfg);
    let mut hist = [0usize; 11];
    let mut n = 0;
    for _ in 0..1000 {
        let f = rec.next().unwrap();
        if f.task == Task::Obstacle {
            n += 1;
            hist[((f.torque * 10.0).round()) as usize] += 1;
            if n < 45 {
                println!(
                    "s {:.1} d {:.2} h {:.2} t {:.2}",
                    f.ego.s, f.ego.d, f.ego.heading_error, f.torque
                );
            }
        }
    }
    println!("{n} obstacle frames, torque histogram (0.0..1.0): {hist:?}");
}
