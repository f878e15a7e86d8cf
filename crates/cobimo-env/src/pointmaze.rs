//! A point mass in the D4RL Maze2D layouts, native (no MuJoCo).
//!
//! Maps and conventions are D4RL's (`maze_model.py`): the map string's rows are the first
//! coordinate, so the observation is (row, column, row velocity, column velocity) in cell
//! units; the goal is the `G` cell; resets pick a uniformly random open cell (the goal
//! included) plus U(−0.1, 0.1) position noise and N(0, 0.1²) velocity; actions in [−1, 1]²
//! drive motors of gear 100 on a sphere of radius 0.1 and density 1000 with joint damping 1,
//! integrated with MuJoCo's Euler scheme (implicit damping) at dt = 0.01 after clipping the
//! velocity to ±5; the sparse reward is 1 within 0.5 of the goal, the dense one
//! exp(−distance); no state is terminal. Horizons: 300 (umaze), 600 (medium), 800 (large).
//!
//! Where it differs from D4RL: walls are the cells themselves, centred on integer
//! coordinates. (D4RL's MuJoCo model puts the ball's body at +1.2 but walls at +1.0, so its
//! walls sit 0.2 off the cells in observation coordinates; the MuJoCo `maze2d-*` tasks
//! keep that.) Contacts stop the ball along the blocked axis (ball treated as a 0.2 square).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::env::{BoxSpace, Env, NeverTerminal, Step, Termination, check_action, check_state};
use crate::error::{EnvError, Result};

pub const U_MAZE: &str = "#####\\#GOO#\\###O#\\#OOO#\\#####";
pub const MEDIUM_MAZE: &str =
    "########\\#OO##OO#\\#OO#OOO#\\##OOO###\\#OO#OOO#\\#O#OO#O#\\#OOO#OG#\\########";
pub const LARGE_MAZE: &str = "############\\#OOOO#OOOOO#\\#O##O#O#O#O#\\#OOOOOO#OOO#\\#O####O###O#\\\
                              #OO#O#OOOOO#\\##O#O#O#O###\\#OO#OOO#OGO#\\############";

pub const DT: f64 = 0.01;
pub const GEAR: f64 = 100.0;
pub const DAMPING: f64 = 1.0;
pub const RADIUS: f64 = 0.1;
pub const MAX_SPEED: f64 = 5.0;
/// Mass of a sphere of radius 0.1 and density 1000, as MuJoCo infers it from the geom.
pub const MASS: f64 = 4.0 / 3.0 * std::f64::consts::PI * RADIUS * RADIUS * RADIUS * 1000.0;

/// A parsed maze: walls, open cells and the goal.
#[derive(Debug, Clone, PartialEq)]
pub struct MazeMap {
    pub rows: usize,
    pub cols: usize,
    wall: Vec<bool>,
    pub goal: (usize, usize),
}

impl MazeMap {
    /// Parses D4RL's map strings: rows separated by `\`, `#` wall, `O` open, `G` goal.
    pub fn parse(spec: &str) -> MazeMap {
        let lines: Vec<&str> = spec.split('\\').map(str::trim).collect();
        let (rows, cols) = (lines.len(), lines[0].len());
        let mut wall = vec![false; rows * cols];
        let mut goal = None;
        for (i, line) in lines.iter().enumerate() {
            assert_eq!(line.len(), cols, "ragged maze map");
            for (j, c) in line.bytes().enumerate() {
                match c {
                    b'#' => wall[i * cols + j] = true,
                    b'G' => goal = Some((i, j)),
                    b'O' | b' ' | b'0' => {}
                    other => panic!("unknown maze tile {}", other as char),
                }
            }
        }
        MazeMap {
            rows,
            cols,
            wall,
            goal: goal.expect("maze has a goal"),
        }
    }

    /// Whether cell (i, j) is a wall; everything outside the map is.
    pub fn is_wall(&self, i: i64, j: i64) -> bool {
        if i < 0 || j < 0 || i as usize >= self.rows || j as usize >= self.cols {
            return true;
        }
        self.wall[i as usize * self.cols + j as usize]
    }

    /// Open cells in D4RL's reset order: the empty cells sorted, then the goal.
    pub fn reset_cells(&self) -> Vec<(usize, usize)> {
        let mut cells: Vec<(usize, usize)> = (0..self.rows)
            .flat_map(|i| (0..self.cols).map(move |j| (i, j)))
            .filter(|&(i, j)| !self.is_wall(i as i64, j as i64) && (i, j) != self.goal)
            .collect();
        cells.sort();
        cells.push(self.goal);
        cells
    }

    /// Whether a ball (as a square of half-width `RADIUS`) at `p` overlaps a wall.
    pub fn collides(&self, p: [f64; 2]) -> bool {
        self.walls_overlapping(p).next().is_some()
    }

    fn walls_overlapping(&self, p: [f64; 2]) -> impl Iterator<Item = (i64, i64)> + '_ {
        // Cell k spans (k − 0.5, k + 0.5); the interval (lo, hi) overlaps cells
        // floor(lo − 0.5) + 1 ..= ceil(hi + 0.5) − 1. Touching is not overlapping.
        let range = |c: f64| {
            (
                (c - RADIUS - 0.5).floor() as i64 + 1,
                (c + RADIUS + 0.5).ceil() as i64 - 1,
            )
        };
        let (i0, i1) = range(p[0]);
        let (j0, j1) = range(p[1]);
        (i0..=i1)
            .flat_map(move |i| (j0..=j1).map(move |j| (i, j)))
            .filter(|&(i, j)| self.is_wall(i, j))
    }
}

/// Sparse or dense reward.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reward {
    Sparse,
    Dense,
}

pub struct PointMaze {
    id: String,
    map: MazeMap,
    reward: Reward,
    horizon: usize,
    target: [f64; 2],
    obs_space: BoxSpace,
    act_space: BoxSpace,
    /// (row, col, row velocity, col velocity)
    state: Option<[f64; 4]>,
    rng: ChaCha8Rng,
    steps: usize,
}

impl PointMaze {
    /// `layout` is `umaze`, `medium` or `large`.
    pub fn new(layout: &str, reward: Reward) -> Option<PointMaze> {
        let (spec, horizon) = match layout {
            "umaze" => (U_MAZE, 300),
            "medium" => (MEDIUM_MAZE, 600),
            "large" => (LARGE_MAZE, 800),
            _ => return None,
        };
        let map = MazeMap::parse(spec);
        let suffix = if reward == Reward::Dense {
            "-dense"
        } else {
            ""
        };
        let inf = f32::INFINITY;
        Some(PointMaze {
            id: format!("pointmaze-{layout}{suffix}"),
            target: [map.goal.0 as f64, map.goal.1 as f64],
            obs_space: BoxSpace::new(vec![-inf; 4], vec![inf; 4]),
            act_space: BoxSpace::new(vec![-1.0; 2], vec![1.0; 2]),
            map,
            reward,
            horizon,
            state: None,
            rng: ChaCha8Rng::seed_from_u64(0),
            steps: 0,
        })
    }

    pub fn map(&self) -> &MazeMap {
        &self.map
    }

    /// The goal position the reward is measured against.
    pub fn target(&self) -> [f64; 2] {
        self.target
    }

    pub fn reward_of(&self, pos: [f64; 2]) -> f64 {
        let d = ((pos[0] - self.target[0]).powi(2) + (pos[1] - self.target[1]).powi(2)).sqrt();
        match self.reward {
            Reward::Sparse => (d <= 0.5) as u8 as f64,
            Reward::Dense => (-d).exp(),
        }
    }

    /// One physics step from `s` under action `a` (already clipped).
    pub fn dynamics(map: &MazeMap, s: [f64; 4], a: [f64; 2]) -> [f64; 4] {
        let mut pos = [s[0], s[1]];
        let mut vel = [
            s[2].clamp(-MAX_SPEED, MAX_SPEED),
            s[3].clamp(-MAX_SPEED, MAX_SPEED),
        ];
        for axis in 0..2 {
            // Euler with implicit damping: (m + dt·b) v' = m v + dt·gear·a.
            vel[axis] = (MASS * vel[axis] + DT * GEAR * a[axis]) / (MASS + DT * DAMPING);
            let mut next = pos;
            next[axis] += DT * vel[axis];
            let blocking: Vec<i64> = map
                .walls_overlapping(next)
                .map(|(i, j)| if axis == 0 { i } else { j })
                .collect();
            if !blocking.is_empty() {
                // Rest against the nearest wall face ahead and lose the velocity into it.
                next[axis] = if vel[axis] > 0.0 {
                    *blocking.iter().min().unwrap() as f64 - 0.5 - RADIUS
                } else {
                    *blocking.iter().max().unwrap() as f64 + 0.5 + RADIUS
                };
                vel[axis] = 0.0;
            }
            pos = next;
        }
        [pos[0], pos[1], vel[0], vel[1]]
    }

    fn obs(s: [f64; 4]) -> Vec<f32> {
        s.iter().map(|&v| v as f32).collect()
    }
}

/// D4RL's maze reset: a uniformly random open cell (the goal included) + U(−0.1, 0.1) on
/// the position, N(0, 0.1²) velocities — (x, y, vx, vy). Shared with the MuJoCo maze2d.
pub(crate) fn draw_reset(map: &MazeMap, rng: &mut ChaCha8Rng) -> [f64; 4] {
    let cells = map.reset_cells();
    let (i, j) = cells[rng.random_range(0..cells.len())];
    let noise = Normal::new(0.0, 0.1).expect("valid");
    [
        i as f64 + rng.random_range(-0.1..0.1),
        j as f64 + rng.random_range(-0.1..0.1),
        noise.sample(rng),
        noise.sample(rng),
    ]
}

impl Env for PointMaze {
    fn id(&self) -> &str {
        &self.id
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }
    fn action_space(&self) -> &BoxSpace {
        &self.act_space
    }
    fn max_episode_steps(&self) -> usize {
        self.horizon
    }
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let s = draw_reset(&self.map, &mut self.rng);
        self.state = Some(s);
        self.steps = 0;
        Self::obs(s)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let a = check_action(&self.id, &self.act_space, action)?;
        let s = self.state.ok_or_else(|| EnvError::NotReset {
            env: self.id.clone(),
        })?;
        let s = Self::dynamics(&self.map, s, [a[0] as f64, a[1] as f64]);
        self.state = Some(s);
        self.steps += 1;
        Ok(Step {
            observation: Self::obs(s),
            reward: self.reward_of([s[0], s[1]]) as f32,
            terminated: false,
            truncated: self.steps >= self.horizon,
        })
    }
    fn state(&self) -> Vec<f64> {
        self.state
            .map(|s| s.to_vec())
            .unwrap_or_else(|| vec![0.0; 4])
    }
    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        check_state(&self.id, state, 4)?;
        self.state = Some([state[0], state[1], state[2], state[3]]);
        Ok(())
    }
    fn state_of_observation(&self, obs: &[f32]) -> Option<Vec<f64>> {
        (obs.len() == 4).then(|| obs.iter().map(|&v| v as f64).collect())
    }
    fn termination(&self) -> Box<dyn Termination> {
        Box::new(NeverTerminal)
    }
    fn reward_of_transition(&self, _: &[f32], _: &[f32], next_obs: &[f32]) -> Option<f32> {
        (next_obs.len() == 4)
            .then(|| self.reward_of([next_obs[0] as f64, next_obs[1] as f64]) as f32)
    }
}
