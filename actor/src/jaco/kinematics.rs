//! The pinch site's pose and its Jacobian with respect to the six arm joints
//! (`mj_jacSite`), a damped-least-squares step that turns a Cartesian twist into joint
//! velocities, and the reset's inverse kinematics built on it.

use std::f64::consts::FRAC_PI_2;

use super::JacoEnv;

/// A 6 x 6 matrix, row-major.
pub type Mat6 = [[f64; 6]; 6];

/// The pinch site's rotation (row-major) that points the hand down, turned by `yaw` about
/// the vertical: `Rz(yaw) * R(DOWN_QUATERNION)`, with `DOWN_QUATERNION = (0, 1/√2, 1/√2, 0)`.
pub fn down_rotation(yaw: f64) -> [f64; 9] {
    let (s, c) = yaw.sin_cos();
    // R(DOWN) = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]; Rz = [[c, -s, 0], [s, c, 0], [0, 0, 1]].
    [-s, c, 0.0, c, s, 0.0, 0.0, 0.0, -1.0]
}

/// Orientation error of `current` with respect to `desired` (both row-major rotation
/// matrices) as a rotation vector in world coordinates, `0.5 Σ c_i × d_i` over the columns.
pub fn orientation_error(current: &[f64; 9], desired: &[f64; 9]) -> [f64; 3] {
    let col = |m: &[f64; 9], i: usize| [m[i], m[3 + i], m[6 + i]];
    let mut e = [0.0; 3];
    for i in 0..3 {
        let (a, b) = (col(current, i), col(desired, i));
        e[0] += 0.5 * (a[1] * b[2] - a[2] * b[1]);
        e[1] += 0.5 * (a[2] * b[0] - a[0] * b[2]);
        e[2] += 0.5 * (a[0] * b[1] - a[1] * b[0]);
    }
    e
}

/// Solves `a x = b` by Gaussian elimination with partial pivoting; `None` if singular.
pub fn solve6(mut a: Mat6, mut b: [f64; 6]) -> Option<[f64; 6]> {
    for col in 0..6 {
        let pivot = (col..6).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        let pivot_row = a[col];
        for row in col + 1..6 {
            let f = a[row][col] / pivot_row[col];
            for (x, p) in a[row][col..].iter_mut().zip(&pivot_row[col..]) {
                *x -= f * p;
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; 6];
    for row in (0..6).rev() {
        let s: f64 = (row + 1..6).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    Some(x)
}

impl JacoEnv {
    /// The pinch site's Jacobian with respect to the arm joints: rows 0-2 translation,
    /// rows 3-5 rotation, columns the six arm dofs. Reads the current kinematics.
    pub fn arm_jacobian(&self) -> Mat6 {
        let (jacp, jacr) = self.data().jac_site(true, true, self.ids().pinch_site);
        let nv = self.data().model().ffi().nv as usize;
        let mut j = [[0.0; 6]; 6];
        for (c, &dof) in self.ids().arm_dof.iter().enumerate() {
            for r in 0..3 {
                j[r][c] = jacp[r * nv + dof];
                j[r + 3][c] = jacr[r * nv + dof];
            }
        }
        j
    }

    /// Joint velocities that realise the pinch site `twist` (linear, angular) by damped
    /// least squares, `Jᵀ (J Jᵀ + λ² I)⁻¹ twist`.
    pub fn joint_velocities_for_twist(&self, twist: &[f64; 6], damping: f64) -> [f64; 6] {
        let j = self.arm_jacobian();
        let mut jjt = [[0.0; 6]; 6];
        for r in 0..6 {
            for c in 0..6 {
                jjt[r][c] = (0..6).map(|k| j[r][k] * j[c][k]).sum::<f64>()
                    + if r == c { damping * damping } else { 0.0 };
            }
        }
        let Some(y) = solve6(jjt, *twist) else {
            return [0.0; 6];
        };
        std::array::from_fn(|c| (0..6).map(|r| j[r][c] * y[r]).sum())
    }
}

/// Starting configurations of the inverse kinematics, tried in order: elbow up, the hand
/// over the table in front of the base, pointing down.
const IK_STARTS: [[f64; 6]; 3] = [
    [-FRAC_PI_2, 3.6, 1.2, -FRAC_PI_2, 0.0, 0.0],
    [4.71, 2.84, 0.5, 0.75, 4.62, 4.48],
    [-FRAC_PI_2, 3.9, 1.6, 0.0, FRAC_PI_2, 0.0],
];

/// Arm joint angles that put the pinch site at `pos` with rotation `rot` (row-major), by
/// damped least squares from fixed starting configurations. Leaves the env's arm at the
/// solution (kinematics forwarded, velocities untouched).
pub fn solve_tcp_pose(env: &mut JacoEnv, pos: [f64; 3], rot: [f64; 9]) -> Result<[f64; 6], String> {
    let ids = env.ids().clone();
    let ranges: Vec<Option<[f64; 2]>> = ids
        .arm_joint
        .iter()
        .map(|&j| env.data().model().jnt_limited()[j].then(|| env.data().model().jnt_range()[j]))
        .collect();
    let mut best = (f64::INFINITY, [0.0; 6]);
    for start in IK_STARTS {
        let mut q = start;
        for _ in 0..300 {
            for (a, v) in ids.arm_qpos.iter().zip(&q) {
                env.data_mut().qpos_mut()[*a] = *v;
            }
            env.data_mut().forward_kinematics();
            let x = env.data().site_xpos()[ids.pinch_site];
            let m = env.data().site_xmat()[ids.pinch_site];
            let ep = [pos[0] - x[0], pos[1] - x[1], pos[2] - x[2]];
            let er = orientation_error(&m, &rot);
            let err = (ep.iter().map(|v| v * v).sum::<f64>()).sqrt()
                + 0.1 * (er.iter().map(|v| v * v).sum::<f64>()).sqrt();
            if err < best.0 {
                best = (err, q);
            }
            if err < 1e-5 {
                return Ok(q);
            }
            let dq =
                env.joint_velocities_for_twist(&[ep[0], ep[1], ep[2], er[0], er[1], er[2]], 0.02);
            let norm = dq.iter().map(|v| v * v).sum::<f64>().sqrt();
            let scale = if norm > 0.3 { 0.3 / norm } else { 1.0 };
            for i in 0..6 {
                q[i] += scale * dq[i];
                if let Some([lo, hi]) = ranges[i] {
                    q[i] = q[i].clamp(lo, hi);
                }
            }
        }
    }
    Err(format!(
        "no arm configuration puts the TCP at {pos:?} pointing down (best error {:.2e})",
        best.0
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn down_rotation_points_the_z_axis_down_and_turns_with_yaw() {
        let r = down_rotation(0.0);
        assert_eq!([r[2], r[5], r[8]], [0.0, 0.0, -1.0]);
        let r = down_rotation(0.3);
        // x axis of the site turned by 0.3 about z from (0, 1, 0).
        assert!((r[0] + 0.3f64.sin()).abs() < 1e-15 && (r[3] - 0.3f64.cos()).abs() < 1e-15);
        assert!(orientation_error(&r, &r).iter().all(|v| v.abs() < 1e-15));
        let e = orientation_error(&down_rotation(0.0), &down_rotation(0.1));
        assert!((e[2] - 0.1f64.sin()).abs() < 1e-12, "{e:?}");
    }

    #[test]
    fn solve6_solves() {
        let mut a = [[0.0; 6]; 6];
        for (i, row) in a.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = if i == j {
                    4.0
                } else {
                    1.0 / (1.0 + i as f64 + j as f64)
                };
            }
        }
        let x = [1.0, -2.0, 3.0, 0.5, 0.0, -1.0];
        let b: [f64; 6] = std::array::from_fn(|i| (0..6).map(|j| a[i][j] * x[j]).sum());
        let got = solve6(a, b).unwrap();
        assert!(
            got.iter().zip(x).all(|(g, w)| (g - w).abs() < 1e-12),
            "{got:?}"
        );
        assert!(solve6([[0.0; 6]; 6], b).is_none());
    }
}
