//! A frame as a small indexed-colour picture (the frames of `comix eval --gif`): the grid with
//! its walls, each agent a filled square in its own colour, each agent's goal (Switch) an
//! outline in that colour, prey as dark red diamonds, and who listens to whom (thesis §3.2.2's
//! c_ij = 1) as a line from the sender to the receiver in the receiver's colour.

use super::Frame;
use crate::env::Scene;

/// Background, grid line, wall and prey colours, then one colour per agent (cycled past 16).
pub const PALETTE: [[u8; 3]; 20] = [
    [250, 250, 250], // background
    [215, 215, 215], // grid lines
    [70, 70, 70],    // walls
    [150, 20, 30],   // prey
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
    [0, 0, 128],
    [128, 128, 0],
    [0, 128, 128],
    [128, 0, 128],
    [255, 215, 0],
    [0, 0, 0],
];
const BACKGROUND: u8 = 0;
const GRID: u8 = 1;
const WALL: u8 = 2;
const PREY: u8 = 3;
const FIRST_AGENT: u8 = 4;

/// Palette index of agent `i`'s colour.
pub fn agent_colour(i: usize) -> u8 {
    FIRST_AGENT + (i % (PALETTE.len() - FIRST_AGENT as usize)) as u8
}

/// An image of palette indices, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Picture {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `[height · width]` indices into [`PALETTE`].
    pub pixels: Vec<u8>,
}

impl Picture {
    fn filled(width: usize, height: usize, colour: u8) -> Self {
        Self {
            width,
            height,
            pixels: vec![colour; width * height],
        }
    }

    fn set(&mut self, x: i64, y: i64, colour: u8) {
        if (0..self.width as i64).contains(&x) && (0..self.height as i64).contains(&y) {
            self.pixels[y as usize * self.width + x as usize] = colour;
        }
    }

    fn rect(&mut self, x0: usize, y0: usize, w: usize, h: usize, colour: u8) {
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                self.set(x as i64, y as i64, colour);
            }
        }
    }

    fn outline(&mut self, x0: usize, y0: usize, side: usize, thick: usize, colour: u8) {
        self.rect(x0, y0, side, thick, colour);
        self.rect(x0, y0 + side - thick, side, thick, colour);
        self.rect(x0, y0, thick, side, colour);
        self.rect(x0 + side - thick, y0, thick, side, colour);
    }

    /// A line (Bresenham), `thick` pixels wide.
    fn line(&mut self, a: (i64, i64), b: (i64, i64), thick: i64, colour: u8) {
        let (dx, dy) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
        let (sx, sy) = (
            if a.0 < b.0 { 1 } else { -1 },
            if a.1 < b.1 { 1 } else { -1 },
        );
        let (mut x, mut y, mut err) = (a.0, a.1, dx + dy);
        loop {
            for oy in 0..thick {
                for ox in 0..thick {
                    self.set(x + ox - thick / 2, y + oy - thick / 2, colour);
                }
            }
            if (x, y) == b {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }
}

/// Pixels per grid cell for a picture about `target` pixels on its longer side (at least 8).
pub fn cell_size(scene: &Scene, target: usize) -> usize {
    (target / scene.width.max(scene.height).max(1)).max(8)
}

/// Draw `frame` with `cell` pixels per grid cell.
pub fn draw(frame: &Frame<'_>, cell: usize) -> Picture {
    let sc = &frame.scene;
    let mut p = Picture::filled(sc.width * cell, sc.height * cell, BACKGROUND);
    grid_and_walls(&mut p, sc, cell);
    for (i, &(x, y)) in sc.goals.iter().enumerate() {
        p.outline(
            x * cell + 1,
            y * cell + 1,
            cell - 2,
            (cell / 8).max(1),
            agent_colour(i),
        );
    }
    for &(x, y) in &sc.prey {
        diamond(&mut p, x * cell, y * cell, cell, PREY);
    }
    if let Some(listen) = frame.listen {
        listening_lines(&mut p, sc, listen, cell);
    }
    let inset = cell / 4;
    for (i, &(x, y)) in sc.agents.iter().enumerate() {
        p.rect(
            x * cell + inset,
            y * cell + inset,
            cell - 2 * inset,
            cell - 2 * inset,
            agent_colour(i),
        );
    }
    p
}

fn grid_and_walls(p: &mut Picture, sc: &Scene, cell: usize) {
    for y in 0..sc.height {
        for x in 0..sc.width {
            if sc.wall(x, y) {
                p.rect(x * cell, y * cell, cell, cell, WALL);
            } else {
                p.outline(x * cell, y * cell, cell, 1, GRID);
            }
        }
    }
}

fn diamond(p: &mut Picture, x0: usize, y0: usize, cell: usize, colour: u8) {
    let (c, r) = ((cell / 2) as i64, (cell / 3) as i64);
    for dy in -r..=r {
        let half = r - dy.abs();
        for dx in -half..=half {
            p.set(x0 as i64 + c + dx, y0 as i64 + c + dy, colour);
        }
    }
}

/// For every c_ik = 1 (receiver i, sender k ≠ i): a line from k's cell to i's, in i's colour.
fn listening_lines(p: &mut Picture, sc: &Scene, listen: &[bool], cell: usize) {
    let n = sc.agents.len();
    let centre =
        |(x, y): (usize, usize)| ((x * cell + cell / 2) as i64, (y * cell + cell / 2) as i64);
    let thick = (cell / 12).max(1) as i64;
    for i in 0..n {
        for k in (0..n).filter(|&k| k != i && listen.get(i * n + k) == Some(&true)) {
            p.line(
                centre(sc.agents[k]),
                centre(sc.agents[i]),
                thick,
                agent_colour(i),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(scene: Scene, listen: Option<&[bool]>) -> Frame<'_> {
        Frame {
            episode: 0,
            t: 0,
            scene,
            text: String::new(),
            step: None,
            listen,
        }
    }

    fn at(p: &Picture, x: usize, y: usize) -> u8 {
        p.pixels[y * p.width + x]
    }

    #[test]
    fn agents_walls_goals_and_prey_land_in_their_cells() {
        let mut sc = Scene::empty(4, 2);
        sc.walls[1] = true; // (1, 0)
        sc.agents = vec![(0, 0), (3, 1)];
        sc.goals = vec![(2, 0), (0, 1)];
        sc.prey = vec![(2, 1)];
        let p = draw(&frame(sc, None), 16);
        assert_eq!((p.width, p.height), (64, 32));
        assert_eq!(
            at(&p, 8, 8),
            agent_colour(0),
            "agent 0 fills the middle of (0, 0)"
        );
        assert_eq!(at(&p, 3 * 16 + 8, 16 + 8), agent_colour(1));
        assert_eq!(at(&p, 16 + 8, 8), WALL);
        assert_eq!(
            at(&p, 2 * 16 + 1, 1),
            agent_colour(0),
            "agent 0's goal outline"
        );
        assert_eq!(at(&p, 2 * 16 + 8, 8), BACKGROUND, "a goal is an outline");
        assert_eq!(at(&p, 2 * 16 + 8, 16 + 8), PREY);
    }

    #[test]
    fn a_listening_pair_is_a_line_in_the_receivers_colour() {
        let mut sc = Scene::empty(5, 1);
        sc.agents = vec![(0, 0), (4, 0)];
        // Agent 1 listens to agent 0; agent 0 to nobody.
        let listen = [false, false, true, false];
        let p = draw(&frame(sc.clone(), Some(&listen)), 16);
        let mid = at(&p, 2 * 16 + 8, 8);
        assert_eq!(mid, agent_colour(1));
        let quiet = draw(&frame(sc, Some(&[false; 4])), 16);
        assert_eq!(at(&quiet, 2 * 16 + 8, 8), BACKGROUND);
    }

    #[test]
    fn agent_colours_differ_and_stay_in_the_palette() {
        let c: Vec<u8> = (0..16).map(agent_colour).collect();
        let mut d = c.clone();
        d.dedup();
        assert_eq!(c.len(), d.len());
        assert!((0..40).all(|i| usize::from(agent_colour(i)) < PALETTE.len()));
    }
}
