//! D4RL's Maze2D in MuJoCo (the `mujoco` feature): `maze2d-umaze | -medium | -large`
//! (and `-dense`), the model built from the map as D4RL's `maze_model.py` builds it — a
//! sphere of radius 0.1 (density 1000) on two slide joints with damping 1, its body at
//! (1.2, 1.2), motors of gear 100 with controls in [−1, 1], every wall cell (w, h) a
//! 0.5 × 0.5 × 0.2 box at (w + 1, h + 1), no gravity, Euler at dt 0.01, one step per
//! action — and D4RL's `MazeEnv` around it: actions clipped, velocities clipped to ±5
//! before each step, observation qpos ++ qvel, the goal cell as target, sparse reward
//! within 0.5 of it (dense: exp(−distance)), resets to a random open cell + U(±0.1) with
//! N(0, 0.1²) velocities, horizons 300 / 600 / 800. Observations are qpos, so the walls
//! sit 0.2 off the map's cells in observation coordinates (the body offset), as in D4RL's
//! data; the native `pointmaze-*` tasks centre them instead.

use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::env::{BoxSpace, Env, NeverTerminal, Step, Termination, check_action, check_state};
use crate::error::{EnvError, Result};
use crate::mujoco_env::{read_state, write_state};
use crate::pointmaze::{MAX_SPEED, MazeMap, PointMaze, Reward, draw_reset};

/// The MJCF of a map, as `maze_model.point_maze` writes it (materials left out: they do
/// not change the physics).
pub fn maze_xml(map: &MazeMap) -> String {
    let mut walls = String::new();
    for w in 0..map.rows {
        for h in 0..map.cols {
            if map.is_wall(w as i64, h as i64) {
                walls.push_str(&format!(
                    "    <geom conaffinity=\"1\" type=\"box\" name=\"wall_{w}_{h}\" pos=\"{} {} 0\" size=\"0.5 0.5 0.2\"/>\n",
                    w as f64 + 1.0,
                    h as f64 + 1.0
                ));
            }
        }
    }
    format!(
        r#"<mujoco model="point_maze">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
  <worldbody>
    <geom name="ground" size="40 40 0.25" pos="0 0 -0.1" type="plane" contype="1" conaffinity="0"/>
    <body name="particle" pos="1.2 1.2 0">
      <geom name="particle_geom" type="sphere" size="0.1" contype="1"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
{walls}  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"#
    )
}

/// The layout and reward of a `maze2d-*` id.
pub fn parse_maze2d(id: &str) -> Option<(&str, Reward)> {
    let rest = id.strip_prefix("maze2d-")?;
    match rest.strip_suffix("-dense") {
        Some(l) => Some((l, Reward::Dense)),
        None => Some((rest, Reward::Sparse)),
    }
    .filter(|(l, _)| matches!(*l, "umaze" | "medium" | "large"))
}

pub struct Maze2d {
    id: String,
    /// Map, target, reward and horizon (the native task's, which are D4RL's).
    maze: PointMaze,
    data: MjData<Arc<MjModel>>,
    obs_space: BoxSpace,
    act_space: BoxSpace,
    rng: ChaCha8Rng,
    steps: usize,
    ready: bool,
}

impl Maze2d {
    pub fn new(id: &str) -> Result<Self> {
        let unknown = || EnvError::UnknownEnv {
            id: id.to_string(),
            known: crate::known_ids().join(", "),
        };
        let (layout, reward) = parse_maze2d(id).ok_or_else(unknown)?;
        let maze = PointMaze::new(layout, reward).ok_or_else(unknown)?;
        crate::mujoco_env::route_mujoco_messages();
        let model =
            MjModel::from_xml_string(&maze_xml(maze.map())).map_err(|e| EnvError::Simulator {
                env: id.to_string(),
                cause: e.to_string(),
            })?;
        let inf = f32::INFINITY;
        Ok(Maze2d {
            id: id.to_string(),
            maze,
            data: MjData::new(Arc::new(model)),
            obs_space: BoxSpace::new(vec![-inf; 4], vec![inf; 4]),
            act_space: BoxSpace::new(vec![-1.0; 2], vec![1.0; 2]),
            rng: ChaCha8Rng::seed_from_u64(0),
            steps: 0,
            ready: false,
        })
    }

    pub fn map(&self) -> &MazeMap {
        self.maze.map()
    }

    fn observe(&self) -> Vec<f32> {
        self.data
            .qpos()
            .iter()
            .chain(self.data.qvel())
            .map(|&v| v as f32)
            .collect()
    }
}

impl Env for Maze2d {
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
        self.maze.max_episode_steps()
    }

    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        self.data.reset();
        let s = draw_reset(self.maze.map(), &mut self.rng);
        write_state(&mut self.data, &s[..2], &s[2..]);
        self.steps = 0;
        self.ready = true;
        self.observe()
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let a = check_action(&self.id, &self.act_space, action)?;
        if !self.ready {
            return Err(EnvError::NotReset {
                env: self.id.clone(),
            });
        }
        // D4RL's clip_velocity: set_state(qpos, clip(qvel, ±5)), then one mj_step.
        let qpos = [self.data.qpos()[0], self.data.qpos()[1]];
        let qvel = [
            self.data.qvel()[0].clamp(-MAX_SPEED, MAX_SPEED),
            self.data.qvel()[1].clamp(-MAX_SPEED, MAX_SPEED),
        ];
        write_state(&mut self.data, &qpos, &qvel);
        for (c, &v) in self.data.ctrl_mut().iter_mut().zip(&a) {
            *c = v as f64;
        }
        self.data.step();
        self.steps += 1;
        let obs = self.observe();
        let reward = self.maze.reward_of([obs[0] as f64, obs[1] as f64]) as f32;
        let truncated = self.steps >= self.max_episode_steps();
        if truncated {
            self.ready = false;
        }
        Ok(Step {
            observation: obs,
            reward,
            terminated: false,
            truncated,
        })
    }

    fn state(&self) -> Vec<f64> {
        read_state(&self.data)
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        check_state(&self.id, state, 4)?;
        write_state(&mut self.data, &state[..2], &state[2..]);
        self.ready = true;
        Ok(())
    }

    fn state_of_observation(&self, obs: &[f32]) -> Option<Vec<f64>> {
        (obs.len() == 4).then(|| obs.iter().map(|&v| v as f64).collect())
    }

    fn termination(&self) -> Box<dyn Termination> {
        Box::new(NeverTerminal)
    }
    fn reward_of_transition(&self, obs: &[f32], action: &[f32], next_obs: &[f32]) -> Option<f32> {
        self.maze.reward_of_transition(obs, action, next_obs)
    }
}
