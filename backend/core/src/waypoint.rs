//! A waypoint of a controller's rollout, in the robot's own frame: what the learnt controllers
//! predict, what their labels hold and what the waypoint follower steers toward.

/// Where the robot should be and which way it should face there, relative to where it is now.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Waypoint {
    /// Forward, in waypoint-spacing units (0.2 m: the published `metric_waypoint_spacing`).
    pub x: f32,
    /// To the left, in the same units.
    pub y: f32,
    /// Cosine of the heading there relative to the robot's (positive turns left).
    pub cos: f32,
    /// Sine of that heading.
    pub sin: f32,
}

impl Waypoint {
    pub const fn new(x: f32, y: f32, cos: f32, sin: f32) -> Self {
        Self { x, y, cos, sin }
    }

    /// From `[x, y, cos, sin]`, the networks' and the files' order.
    pub const fn from_array([x, y, cos, sin]: [f32; 4]) -> Self {
        Self { x, y, cos, sin }
    }

    /// `[x, y, cos, sin]`.
    pub const fn to_array(self) -> [f32; 4] {
        [self.x, self.y, self.cos, self.sin]
    }

    /// The waypoint seen in a mirror (left and right swapped).
    pub fn mirrored(self) -> Self {
        Self {
            y: -self.y,
            sin: -self.sin,
            ..self
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_and_mirrors_swap_sides() {
        let w = Waypoint::from_array([1.0, 0.5, 0.8, 0.6]);
        assert_eq!(w.to_array(), [1.0, 0.5, 0.8, 0.6]);
        assert_eq!(w.mirrored().to_array(), [1.0, -0.5, 0.8, -0.6]);
        assert_eq!(w.mirrored().mirrored(), w);
    }
}
