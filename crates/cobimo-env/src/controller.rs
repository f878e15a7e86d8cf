//! D4RL's maze controller: Q-iteration over the grid picks a path of waypoints to the
//! target cell; a PD law (gains 10 and −1) drives the ball along them (D4RL's
//! `waypoint_controller.py`: a waypoint is passed once the ball is within 0.1 of it and
//! moved less than 0.1 since the last step; the target is solved the same way).

use crate::pointmaze::MazeMap;

const ACTIONS: [(i64, i64); 5] = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)];

/// Q-values of the grid MDP: 5 actions (stay, ±row, ±column; moves into walls stay), reward 1
/// on arriving at `target`, which ends the episode, discount `gamma`. With the target
/// absorbing, values are exactly γ^(distance − 1) after as many sweeps as the longest
/// distance, so iteration stops at a fixed point; its greedy paths are D4RL's (shortest).
/// Returns Q as `[rows·cols][5]` (rows of walls stay zero).
pub fn q_iteration(map: &MazeMap, target: (usize, usize), gamma: f64) -> Vec<[f64; 5]> {
    let n = map.rows * map.cols;
    let idx = |i: i64, j: i64| i as usize * map.cols + j as usize;
    let next = |i: i64, j: i64, a: usize| {
        let (ni, nj) = (i + ACTIONS[a].0, j + ACTIONS[a].1);
        if map.is_wall(ni, nj) {
            (i, j)
        } else {
            (ni, nj)
        }
    };
    let mut q = vec![[0.0f64; 5]; n];
    for _ in 0..=n {
        let v: Vec<f64> = q
            .iter()
            .map(|r| r.iter().copied().fold(f64::MIN, f64::max))
            .collect();
        let mut change = 0.0f64;
        for i in 0..map.rows as i64 {
            for j in 0..map.cols as i64 {
                if map.is_wall(i, j) {
                    continue;
                }
                for (a, qa) in q[idx(i, j)].iter_mut().enumerate() {
                    let (ni, nj) = next(i, j, a);
                    let arrived = (ni as usize, nj as usize) == target;
                    let new = if arrived { 1.0 } else { gamma * v[idx(ni, nj)] };
                    change = change.max((new - *qa).abs());
                    *qa = new;
                }
            }
        }
        if change == 0.0 {
            break;
        }
    }
    q
}

/// The greedy path of cells from `start` to `target` under `q` (first best action wins
/// ties), excluding `start`.
pub fn greedy_path(
    map: &MazeMap,
    q: &[[f64; 5]],
    start: (usize, usize),
    target: (usize, usize),
) -> Vec<(usize, usize)> {
    let mut path = Vec::new();
    let (mut i, mut j) = (start.0 as i64, start.1 as i64);
    for _ in 0..map.rows * map.cols {
        if (i as usize, j as usize) == target {
            break;
        }
        let row = &q[i as usize * map.cols + j as usize];
        let mut best = 0;
        for a in 1..5 {
            if row[a] > row[best] {
                best = a;
            }
        }
        let (ni, nj) = (i + ACTIONS[best].0, j + ACTIONS[best].1);
        if !map.is_wall(ni, nj) {
            i = ni;
            j = nj;
        }
        path.push((i as usize, j as usize));
    }
    path
}

/// The waypoint controller. Call [`WaypointController::action`] every step with the ball's
/// position and velocity and the current target.
#[derive(Debug, Clone)]
pub struct WaypointController {
    map: MazeMap,
    pub p_gain: f64,
    pub d_gain: f64,
    pub solve_thresh: f64,
    pub vel_thresh: f64,
    target: Option<(usize, usize)>,
    target_pos: [f64; 2],
    waypoints: Vec<[f64; 2]>,
    index: usize,
    prev_loc: [f64; 2],
}

fn grid(p: [f64; 2]) -> (usize, usize) {
    (
        p[0].round().max(0.0) as usize,
        p[1].round().max(0.0) as usize,
    )
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl WaypointController {
    pub fn new(map: MazeMap) -> Self {
        WaypointController {
            map,
            p_gain: 10.0,
            d_gain: -1.0,
            solve_thresh: 0.1,
            vel_thresh: 0.1,
            target: None,
            target_pos: [0.0; 2],
            waypoints: Vec::new(),
            index: 0,
            prev_loc: [0.0; 2],
        }
    }

    fn plan(&mut self, start: [f64; 2], target: (usize, usize)) {
        let q = q_iteration(&self.map, target, 0.99);
        let path = greedy_path(&self.map, &q, grid(start), target);
        self.waypoints = path.iter().map(|&(i, j)| [i as f64, j as f64]).collect();
        if self.waypoints.is_empty() {
            self.waypoints.push([target.0 as f64, target.1 as f64]);
        }
        self.index = 0;
        self.prev_loc = start;
        self.target = Some(target);
        self.target_pos = [target.0 as f64, target.1 as f64];
    }

    /// The action for this step, and whether the target counts as reached (within
    /// `solve_thresh` and nearly at rest).
    pub fn action(&mut self, pos: [f64; 2], vel: [f64; 2], target: [f64; 2]) -> ([f32; 2], bool) {
        let cell = grid(target);
        if self.target != Some(cell) {
            self.plan(pos, cell);
        }
        let moved = dist(self.prev_loc, pos);
        let solved = dist(pos, self.target_pos) < self.solve_thresh && moved < self.vel_thresh;
        let wp = if solved {
            self.target_pos
        } else {
            self.waypoints[self.index]
        };
        let a = [
            (self.p_gain * (wp[0] - pos[0]) + self.d_gain * vel[0]).clamp(-1.0, 1.0) as f32,
            (self.p_gain * (wp[1] - pos[1]) + self.d_gain * vel[1]).clamp(-1.0, 1.0) as f32,
        ];
        if !solved
            && dist(pos, wp) < self.solve_thresh
            && moved < self.vel_thresh
            && self.index + 1 < self.waypoints.len()
        {
            self.index += 1;
        }
        self.prev_loc = pos;
        (a, solved)
    }
}
