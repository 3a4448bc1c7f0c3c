//! The five Jaco tasks of MERL (`papers/merl.md`, appendix B and B.2; `TASKS.md`): their
//! targets, staged rewards with gating, and success criteria, as pure functions of a few
//! positions so that they can be checked on hand-made states.
//!
//! Every stage term is divided by the task's number of stages N, so a step earns at most 1:
//!
//! - `reach = tol(d(tcp, obj), (0, 0.05), 0.05)` (gaussian, value 0.1 at the margin);
//! - `vertical = tol(cos(hand axis, -z), (0.99, 1), 0.99)` (gaussian), the hand axis being
//!   the pinch site's z axis (it points down in the reset pose);
//! - `float = clip(z_obj / z_target, 0, 1)`;
//! - `push` and `lift = tol(d(obj, target), (0, PLACE_BOUND), PLACE_MARGIN, long_tail)`.
//!
//! The margins the paper leaves open, chosen here: the push/lift term is 1 exactly inside
//! the success radius (`PLACE_BOUND` = 0.01 m, the paper's success threshold) and falls off
//! with a long tail over `PLACE_MARGIN` = 0.1 m (0.1 at 11 cm, 0.41 at 5 cm, 0.03 at 20 cm).
//! TASKS.md writes the term as `tol(d, (0, ε), ε)` with one ε; one ε cannot both match the
//! 1 cm success radius and give a usable slope across the 20-30 cm a box travels, so the
//! bound and the margin are separate constants. The reach gate (`d(tcp, obj) < 0.05`) and
//! the float gate (`z_obj > 0.035`) are the paper's ε_reaching and ε_floating. Gates are
//! cumulative: a later stage's term counts only while every earlier gate is open.

use crate::rewards::{DEFAULT_VALUE_AT_MARGIN, Sigmoid, tolerance, tolerance_gaussian};

use super::scene::{BOX_HALF_SIZE, CYLINDER_HALF_HEIGHT, CYLINDER_XY, Prop, SceneSpec};

/// Reach term bound and margin, and the reach gate (ε_reaching), in metres.
pub const REACH_RADIUS: f64 = 0.05;
/// The vertical term's lower bound on cos(hand axis, -z) and its margin.
pub const VERTICAL_COS: f64 = 0.99;
/// Float gate (ε_floating): the lift term opens once the box centre is above this height.
pub const FLOAT_GATE_HEIGHT: f64 = 0.035;
/// Push / lift term: 1 within this distance of the target (the success radius).
pub const PLACE_BOUND: f64 = 0.01;
/// Push / lift term: long-tail margin beyond [`PLACE_BOUND`] (the open ε of the paper).
pub const PLACE_MARGIN: f64 = 0.1;
/// reach-duplo succeeds with the TCP within this distance of the duplo.
pub const REACH_SUCCESS_RADIUS: f64 = 0.05;
/// move, lift, push and stack succeed with the box centre within this distance of the target.
pub const PLACE_SUCCESS_RADIUS: f64 = 0.01;
/// The move and push target. TASKS.md gives (0, -0.2, 0.0125), the resting centre height of
/// a 0.0125 m half-size box; with the specified 0.025 m half-size box the centre rests at
/// 0.025 m and could never come within 1 cm of z = 0.0125, so the target is the box's
/// resting centre at (0, -0.2).
pub const MOVE_TARGET: [f64; 3] = [0.0, -0.2, BOX_HALF_SIZE];
/// The lift target, in the air.
pub const LIFT_TARGET: [f64; 3] = [0.0, 0.0, 0.18];
/// The stack target: the box centre one half-size above the cylinder's top centre.
pub const STACK_TARGET: [f64; 3] = [
    CYLINDER_XY[0],
    CYLINDER_XY[1],
    2.0 * CYLINDER_HALF_HEIGHT + BOX_HALF_SIZE,
];

/// Which task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JacoTask {
    /// Bring the TCP to a duplo. N = 1: reach.
    ReachDuplo,
    /// Move a box to a target on the table. N = 2: reach; + push once reached.
    MoveBox,
    /// Lift a box to a target in the air. N = 4: reach + vertical; + float once reached;
    /// + lift once the box is above the float gate.
    LiftBox,
    /// Move a box to the table target under an occluding disk. N = 3, as the paper's B.2
    /// writes it: reach + vertical; + push once reached. (TASKS.md says "as move-box"; the
    /// paper's formula for this task has the vertical term, and the paper is followed.)
    PushBoxWithObstacle,
    /// Put a box on top of a cylinder. N = 4, as lift-box with the stack target.
    PickAndStack,
}

/// One registered Jaco task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JacoTaskDef {
    /// Registry name, `jaco/<task>`.
    pub name: &'static str,
    /// The task.
    pub task: JacoTask,
}

/// Every Jaco task of TASKS.md.
pub const TASKS: &[JacoTaskDef] = &[
    JacoTaskDef {
        name: "jaco/reach-duplo",
        task: JacoTask::ReachDuplo,
    },
    JacoTaskDef {
        name: "jaco/move-box",
        task: JacoTask::MoveBox,
    },
    JacoTaskDef {
        name: "jaco/lift-box",
        task: JacoTask::LiftBox,
    },
    JacoTaskDef {
        name: "jaco/push-box-with-obstacle",
        task: JacoTask::PushBoxWithObstacle,
    },
    JacoTaskDef {
        name: "jaco/pick-and-stack",
        task: JacoTask::PickAndStack,
    },
];

/// Looks a task up by registry name.
pub fn find_task(name: &str) -> Option<&'static JacoTaskDef> {
    TASKS.iter().find(|t| t.name == name)
}

impl JacoTask {
    /// The objects the task adds to the scene.
    pub fn scene(self) -> SceneSpec {
        match self {
            JacoTask::ReachDuplo => SceneSpec {
                prop: Prop::Duplo,
                target_marker: None,
                obstacle: false,
                cylinder: false,
            },
            JacoTask::MoveBox => SceneSpec {
                prop: Prop::Box,
                target_marker: Some(MOVE_TARGET),
                obstacle: false,
                cylinder: false,
            },
            JacoTask::LiftBox => SceneSpec {
                prop: Prop::Box,
                target_marker: Some(LIFT_TARGET),
                obstacle: false,
                cylinder: false,
            },
            JacoTask::PushBoxWithObstacle => SceneSpec {
                prop: Prop::Box,
                target_marker: Some(MOVE_TARGET),
                obstacle: true,
                cylinder: false,
            },
            JacoTask::PickAndStack => SceneSpec {
                prop: Prop::Box,
                target_marker: None,
                obstacle: false,
                cylinder: true,
            },
        }
    }

    /// The number of stages N (each stage term is divided by it).
    pub fn n_stages(self) -> usize {
        match self {
            JacoTask::ReachDuplo => 1,
            JacoTask::MoveBox => 2,
            JacoTask::PushBoxWithObstacle => 3,
            JacoTask::LiftBox | JacoTask::PickAndStack => 4,
        }
    }

    /// The target the box goes to; `None` for reach (the duplo is the target).
    pub fn target(self) -> Option<[f64; 3]> {
        match self {
            JacoTask::ReachDuplo => None,
            JacoTask::MoveBox | JacoTask::PushBoxWithObstacle => Some(MOVE_TARGET),
            JacoTask::LiftBox => Some(LIFT_TARGET),
            JacoTask::PickAndStack => Some(STACK_TARGET),
        }
    }
}

/// What the reward reads from the simulation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RewardInputs {
    /// The TCP (pinch site) position.
    pub tcp: [f64; 3],
    /// The object's centre (box centre; the duplo's bounding-box centre).
    pub obj: [f64; 3],
    /// The hand's axis: the pinch site's z axis in world coordinates (unit).
    pub hand_axis: [f64; 3],
}

/// A step's reward, split into its stage terms (each already divided by N; a term whose
/// gate is closed is 0).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Reward {
    /// The sum of the terms, in [0, 1].
    pub total: f64,
    /// reach / N.
    pub reach: f64,
    /// vertical / N (0 for tasks without it).
    pub vertical: f64,
    /// float / N (0 until the reach gate opens, and for tasks without it).
    pub float: f64,
    /// push / N or lift / N (0 until its gate opens).
    pub place: f64,
    /// The task's success criterion holds.
    pub success: bool,
}

/// Euclidean distance.
pub fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn place_term(obj: &[f64; 3], target: &[f64; 3]) -> f64 {
    tolerance(
        distance(obj, target),
        (0.0, PLACE_BOUND),
        PLACE_MARGIN,
        Sigmoid::LongTail,
        DEFAULT_VALUE_AT_MARGIN,
    )
}

/// The staged reward and the success flag of `task` at `inputs`.
pub fn reward(task: JacoTask, inputs: &RewardInputs) -> Reward {
    let n = task.n_stages() as f64;
    let d_reach = distance(&inputs.tcp, &inputs.obj);
    let reach = tolerance_gaussian(d_reach, (0.0, REACH_RADIUS), REACH_RADIUS) / n;
    let reached = d_reach < REACH_RADIUS;
    // cos(hand axis, -z) for a unit hand axis.
    let cos_down = -inputs.hand_axis[2];
    let vertical_term = || tolerance_gaussian(cos_down, (VERTICAL_COS, 1.0), VERTICAL_COS) / n;
    let mut r = Reward {
        reach,
        ..Reward::default()
    };
    match task {
        JacoTask::ReachDuplo => {
            r.success = d_reach < REACH_SUCCESS_RADIUS;
        }
        JacoTask::MoveBox | JacoTask::PushBoxWithObstacle => {
            let target = MOVE_TARGET;
            if task == JacoTask::PushBoxWithObstacle {
                r.vertical = vertical_term();
            }
            if reached {
                r.place = place_term(&inputs.obj, &target) / n;
            }
            r.success = distance(&inputs.obj, &target) < PLACE_SUCCESS_RADIUS;
        }
        JacoTask::LiftBox | JacoTask::PickAndStack => {
            let target = if task == JacoTask::LiftBox {
                LIFT_TARGET
            } else {
                STACK_TARGET
            };
            r.vertical = vertical_term();
            if reached {
                r.float = (inputs.obj[2] / target[2]).clamp(0.0, 1.0) / n;
                if inputs.obj[2] > FLOAT_GATE_HEIGHT {
                    r.place = place_term(&inputs.obj, &target) / n;
                }
            }
            r.success = distance(&inputs.obj, &target) < PLACE_SUCCESS_RADIUS;
        }
    }
    r.total = r.reach + r.vertical + r.float + r.place;
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    const DOWN: [f64; 3] = [0.0, 0.0, -1.0];

    fn at(tcp: [f64; 3], obj: [f64; 3], hand_axis: [f64; 3]) -> RewardInputs {
        RewardInputs {
            tcp,
            obj,
            hand_axis,
        }
    }

    #[test]
    fn stage_counts_and_targets() {
        let n: Vec<usize> = TASKS.iter().map(|t| t.task.n_stages()).collect();
        assert_eq!(n, vec![1, 2, 4, 3, 4]);
        assert!((STACK_TARGET[2] - 0.105).abs() < 1e-12);
        assert!(find_task("jaco/lift-box").is_some() && find_task("jaco/lift").is_none());
    }

    #[test]
    fn push_term_is_zero_until_the_reach_gate_opens() {
        // The box sits on the target, the TCP is 6 cm away: only the reach term counts.
        let far = reward(
            JacoTask::MoveBox,
            &at([0.0, -0.2, 0.085], MOVE_TARGET, DOWN),
        );
        assert_eq!(far.place, 0.0);
        assert!(far.success, "success is about the box only");
        assert!((far.total - far.reach).abs() < 1e-15);
        // 4 cm away: the gate is open and the push term is its full 1/2.
        let near = reward(
            JacoTask::MoveBox,
            &at([0.0, -0.2, 0.065], MOVE_TARGET, DOWN),
        );
        assert_eq!(near.place, 0.5);
        assert_eq!(near.total, 1.0);
    }

    #[test]
    fn float_and_lift_terms_open_in_order() {
        let obj_table = [0.0, 0.0, 0.025];
        // Not reached: reach and vertical only.
        let r = reward(JacoTask::LiftBox, &at([0.0, 0.0, 0.2], obj_table, DOWN));
        assert_eq!((r.float, r.place), (0.0, 0.0));
        assert_eq!(r.vertical, 0.25);
        // Reached, box on the table (below the float gate): float opens, lift does not.
        let r = reward(JacoTask::LiftBox, &at([0.0, 0.0, 0.03], obj_table, DOWN));
        assert!((r.float - 0.25 * 0.025 / 0.18).abs() < 1e-12, "{r:?}");
        assert_eq!(r.place, 0.0);
        // Just below and just above the float gate.
        let r = reward(
            JacoTask::LiftBox,
            &at([0.0, 0.0, 0.04], [0.0, 0.0, 0.0349], DOWN),
        );
        assert_eq!(r.place, 0.0);
        let r = reward(
            JacoTask::LiftBox,
            &at([0.0, 0.0, 0.04], [0.0, 0.0, 0.0351], DOWN),
        );
        assert!(r.place > 0.0);
        // At the target with the hand on it: everything is full.
        let r = reward(JacoTask::LiftBox, &at([0.0, 0.0, 0.19], LIFT_TARGET, DOWN));
        assert!((r.total - 1.0).abs() < 1e-12 && r.success, "{r:?}");
        // The box in the air but the hand away: the lift term stays shut (cumulative gates).
        let r = reward(JacoTask::LiftBox, &at([0.3, 0.0, 0.19], LIFT_TARGET, DOWN));
        assert_eq!((r.float, r.place), (0.0, 0.0));
    }

    #[test]
    fn vertical_term_follows_the_hand_axis() {
        let obj = [0.0, 0.0, 0.025];
        let tilted = [0.0, (1.0f64 - 0.98f64 * 0.98).sqrt(), -0.98];
        let r_down = reward(JacoTask::PickAndStack, &at([0.0, 0.0, 0.3], obj, DOWN));
        let r_tilt = reward(JacoTask::PickAndStack, &at([0.0, 0.0, 0.3], obj, tilted));
        assert_eq!(r_down.vertical, 0.25);
        assert!(r_tilt.vertical < 0.25 && r_tilt.vertical > 0.0);
        let r_up = reward(
            JacoTask::PushBoxWithObstacle,
            &at([0.0, 0.0, 0.3], obj, [0.0, 0.0, 1.0]),
        );
        assert!(r_up.vertical < 0.05 / 3.0, "{r_up:?}");
        assert_eq!(
            reward(
                JacoTask::MoveBox,
                &at([0.0, 0.0, 0.3], obj, [0.0, 0.0, 1.0])
            )
            .vertical,
            0.0
        );
    }

    #[test]
    fn success_fires_exactly_at_the_thresholds() {
        let duplo = [0.05, 0.0, 0.012];
        let tcp = |d: f64| [duplo[0], duplo[1], duplo[2] + d];
        assert!(reward(JacoTask::ReachDuplo, &at(tcp(0.0499), duplo, DOWN)).success);
        assert!(!reward(JacoTask::ReachDuplo, &at(tcp(0.0501), duplo, DOWN)).success);
        for task in [
            JacoTask::MoveBox,
            JacoTask::LiftBox,
            JacoTask::PushBoxWithObstacle,
            JacoTask::PickAndStack,
        ] {
            let Some(t) = task.target() else {
                panic!("{task:?} has a target")
            };
            let inside = [t[0] + 0.0099, t[1], t[2]];
            let outside = [t[0], t[1] - 0.0101, t[2]];
            assert!(reward(task, &at(inside, inside, DOWN)).success, "{task:?}");
            assert!(
                !reward(task, &at(outside, outside, DOWN)).success,
                "{task:?}"
            );
        }
    }

    #[test]
    fn reward_stays_in_the_unit_interval() {
        // A deterministic sweep over positions and hand axes.
        let mut worst = (f64::INFINITY, f64::NEG_INFINITY);
        for task in TASKS.iter().map(|t| t.task) {
            for i in 0..4000 {
                let f = |k: f64| ((i as f64) * k).sin();
                let tcp = [0.3 * f(0.37), 0.3 * f(0.51), 0.2 + 0.2 * f(0.13)];
                let obj = [0.2 * f(0.71), 0.2 * f(0.29), 0.1 + 0.1 * f(0.43)];
                let (a, b) = (3.0 * f(0.11), 1.5 * f(0.23));
                let axis = [b.cos() * a.cos(), b.cos() * a.sin(), b.sin()];
                let r = reward(task, &at(tcp, obj, axis));
                worst = (worst.0.min(r.total), worst.1.max(r.total));
                assert!((0.0..=1.0).contains(&r.total), "{task:?} {r:?}");
            }
        }
        assert!(
            worst.0 < 0.01 && worst.1 > 0.3,
            "the sweep covers the range: {worst:?}"
        );
    }
}
