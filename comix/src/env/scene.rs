//! What a picture of an env state needs, in grid cells: the grid, its walls, each agent's cell,
//! each agent's goal (Switch) and the live prey (Predator-Prey). The text frames
//! (`MultiAgentEnv::render`) and the animated images of `comix eval --gif` both draw from the
//! env; this is the structured form the images use.

/// One env state, in grid cells (x to the right, y down).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Scene {
    /// Grid width in cells.
    pub width: usize,
    /// Grid height in cells.
    pub height: usize,
    /// `[height · width]`, row-major: whether each cell is a wall.
    pub walls: Vec<bool>,
    /// Each agent's cell `[n]`.
    pub agents: Vec<(usize, usize)>,
    /// Each agent's goal cell, where agents have their own goal (Switch) `[n]`; else empty.
    pub goals: Vec<(usize, usize)>,
    /// The cells of the prey still on the grid (Predator-Prey).
    pub prey: Vec<(usize, usize)>,
}

impl Scene {
    /// A scene of a `width × height` grid without walls, agents or prey.
    pub fn empty(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            walls: vec![false; width * height],
            ..Self::default()
        }
    }

    /// Whether cell (x, y) is a wall.
    pub fn wall(&self, x: usize, y: usize) -> bool {
        self.walls[y * self.width + x]
    }
}
