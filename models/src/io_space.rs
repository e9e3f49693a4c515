//! What happens to proprio before the policy and to actions after it, outside the networks:
//! the quaternion's sign, normalisation, and the clamp to the action space. One place, used by
//! the trainer and the service alike, so that both see the same numbers.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Panda's TCP orientation pointing straight down, (qw, qx, qy, qz) = (0, 1, 0, 0): ManiSkill's
/// rest pose and the reference hemisphere of PullCubeTool's proprio.
pub const PANDA_TCP_DOWN: [f32; 4] = [0.0, 1.0, 0.0, 0.0];

/// Where a unit quaternion sits in the proprio vector, and the reference that fixes its sign.
///
/// q and -q are the same rotation; a network sees them as two far-apart inputs. The convention:
/// the sign is chosen so that q . reference >= 0. The reference should be a pose the robot is
/// near most of the time (then the flip happens only 90 degrees or more away from it); a
/// "qw >= 0" rule is the wrong one for a gripper pointing down, whose qw is about 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QuaternionSpec {
    /// Index of the first of the four components in the whole proprio vector.
    pub offset: usize,
    /// The reference quaternion, in the proprio's component order (samtm's collector writes
    /// qw, qx, qy, qz); any non-zero length, only its direction matters.
    pub reference: [f32; 4],
}

impl QuaternionSpec {
    /// The PullCubeTool proprio layout (tcp x, y, z, qw, qx, qy, qz, fingers).
    pub fn panda_tcp() -> Self {
        Self {
            offset: 3,
            reference: PANDA_TCP_DOWN,
        }
    }

    /// Checks the offset against the proprio length and the reference for a direction.
    pub fn check(&self, proprio_dim: usize) -> Result<()> {
        let norm2: f32 = self.reference.iter().map(|x| x * x).sum();
        if self.offset + 4 > proprio_dim || !(norm2.is_finite() && norm2 > 0.0) {
            return Err(ModelError::InvalidConfig {
                reason: format!(
                    "proprio_quaternion: offset {} needs 4 values inside proprio of {proprio_dim}, \
                     reference must be finite and non-zero",
                    self.offset
                ),
            });
        }
        Ok(())
    }

    /// Flips the quaternion in `proprio` in place to the reference's hemisphere.
    pub fn canonicalize(&self, proprio: &mut [f32]) {
        if let Some(q) = proprio.get_mut(self.offset..self.offset + 4) {
            canonicalize_quaternion(q, &self.reference);
        }
    }
}

/// Negates `q` (4 values) when its dot product with `reference` is negative. A quaternion
/// exactly orthogonal to the reference keeps its sign.
pub fn canonicalize_quaternion(q: &mut [f32], reference: &[f32; 4]) {
    let dot: f32 = q.iter().zip(reference).map(|(a, b)| a * b).sum();
    if dot < 0.0 {
        q.iter_mut().for_each(|x| *x = -*x);
    }
}

/// The environment's action space: the service clamps de-normalised actions into it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionSpace {
    /// Control mode the actions are for (informative), e.g. `"pd_ee_delta_pose"`.
    #[serde(default)]
    pub control_mode: String,
    /// Lower bound per dimension.
    pub low: Vec<f32>,
    /// Upper bound per dimension.
    pub high: Vec<f32>,
}

impl ActionSpace {
    /// Checks the bounds against the action dimension.
    pub fn check(&self, action_dim: usize) -> Result<()> {
        let ok = self.low.len() == action_dim
            && self.high.len() == action_dim
            && self
                .low
                .iter()
                .zip(&self.high)
                .all(|(l, h)| l.is_finite() && h.is_finite() && l <= h);
        if ok {
            Ok(())
        } else {
            Err(ModelError::InvalidConfig {
                reason: format!(
                    "action_space: need {action_dim} finite bounds with low <= high, got {} low / {} high",
                    self.low.len(),
                    self.high.len()
                ),
            })
        }
    }

    /// Clamps `action` (de-normalised, one action) into the bounds, in place.
    pub fn clamp(&self, action: &mut [f32]) {
        for ((a, l), h) in action.iter_mut().zip(&self.low).zip(&self.high) {
            *a = a.clamp(*l, *h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn q_and_minus_q_canonicalise_to_the_same_values() {
        let spec = QuaternionSpec::panda_tcp();
        let q = [0.02f32, 0.99, -0.1, 0.05];
        let mut a = [0.1, 0.2, 0.3, q[0], q[1], q[2], q[3], 0.04, 0.04];
        let mut b = [0.1, 0.2, 0.3, -q[0], -q[1], -q[2], -q[3], 0.04, 0.04];
        spec.canonicalize(&mut a);
        spec.canonicalize(&mut b);
        assert_eq!(a, b);
        assert_eq!(&a[3..7], &q, "the reference hemisphere keeps its sign");
        assert_eq!(&a[..3], &[0.1, 0.2, 0.3], "other values untouched");
    }

    #[test]
    fn a_near_zero_qw_does_not_decide_the_sign() {
        // qw flips sign between these two poses, which are 0.02 rad apart: a "qw >= 0" rule
        // would map them to opposite quaternions; the reference rule does not.
        let mut a = [0.005f32, 0.9999, 0.0, 0.0];
        let mut b = [-0.005f32, 0.9999, 0.0, 0.0];
        canonicalize_quaternion(&mut a, &PANDA_TCP_DOWN);
        canonicalize_quaternion(&mut b, &PANDA_TCP_DOWN);
        assert!(a[1] > 0.0 && b[1] > 0.0);
    }

    #[test]
    fn bad_specs_are_config_errors() {
        assert!(QuaternionSpec::panda_tcp().check(9).is_ok());
        assert!(QuaternionSpec::panda_tcp().check(6).is_err());
        let zero = QuaternionSpec {
            reference: [0.0; 4],
            ..QuaternionSpec::panda_tcp()
        };
        assert!(zero.check(9).is_err());
        let space = ActionSpace {
            control_mode: String::new(),
            low: vec![-1.0; 2],
            high: vec![1.0; 3],
        };
        assert!(space.check(3).is_err());
    }

    #[test]
    fn clamp_is_to_the_bounds() {
        let space = ActionSpace {
            control_mode: "pd_ee_delta_pose".into(),
            low: vec![-1.0, -0.5],
            high: vec![1.0, 0.5],
        };
        let mut a = [1.7, -0.2];
        space.clamp(&mut a);
        assert_eq!(a, [1.0, -0.2]);
    }
}
