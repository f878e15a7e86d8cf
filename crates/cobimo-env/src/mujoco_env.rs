//! hopper, walker2d and halfcheetah in MuJoCo 3.17 (the `mujoco` feature), with the
//! semantics of [`Locomotion`]. The model files are Gymnasium's, embedded at build time
//! from `COBIMO_MUJOCO_ASSETS` (`cargo xtask setup-mujoco`), so the binary needs no files
//! at run time; the simulator is MuJoCo's C library through `mujoco-rs`.
//!
//! One step is Gymnasium's `MujocoEnv.do_simulation`: ctrl ← action, `frame_skip` calls of
//! `mj_step`. `set_state` is Gymnasium's: qpos, qvel, then `mj_forward`. The conformance
//! test (`tests/mujoco.rs`) steps Gymnasium's v4 classes beside these.

use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::env::{BoxSpace, Env, Step, Termination, check_action, check_state};
use crate::error::{EnvError, Result};
use crate::locomotion::{Locomotion, LocomotionTermination, VelocityNoise};

/// The model XML of a task, as Gymnasium ships it.
pub fn model_xml(task: Locomotion) -> &'static str {
    match task {
        Locomotion::Hopper => include_str!(concat!(env!("COBIMO_MUJOCO_ASSETS"), "/hopper.xml")),
        Locomotion::Walker2d => {
            include_str!(concat!(env!("COBIMO_MUJOCO_ASSETS"), "/walker2d.xml"))
        }
        Locomotion::HalfCheetah => {
            include_str!(concat!(env!("COBIMO_MUJOCO_ASSETS"), "/half_cheetah.xml"))
        }
    }
}

/// A locomotion task in MuJoCo.
pub struct MujocoEnv {
    task: Locomotion,
    id: String,
    data: MjData<Arc<MjModel>>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    dt: f64,
    obs_space: BoxSpace,
    act_space: BoxSpace,
    rng: ChaCha8Rng,
    t: usize,
    ready: bool,
}

impl std::fmt::Debug for MujocoEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MujocoEnv").field("id", &self.id).finish()
    }
}

/// MuJoCo's messages through `tracing` instead of its own stdout printing (which would mix
/// with the JSON some commands print): warnings (a diverging simulation) as warnings, but
/// for the deprecation notes Gymnasium's models raise; everything else at debug level.
pub(crate) fn route_mujoco_messages() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    fn handler(msg: &mujoco_rs::prelude::MjLogMessage) {
        use mujoco_rs::wrappers::mj_logging::MjtLogLevel;
        let text = msg.subject();
        let serious = matches!(
            msg.level(),
            MjtLogLevel::mjLOG_WARNING | MjtLogLevel::mjLOG_ERROR
        );
        if serious && !text.contains("deprecated") {
            tracing::warn!(target: "mujoco", "{text}");
        } else {
            tracing::debug!(target: "mujoco", "{text}");
        }
    }
    // SAFETY: the first environment calls this before it loads a model, and no model or
    // simulation exists before the first environment does.
    ONCE.call_once(|| unsafe { mujoco_rs::logging::set_log_handler(handler) });
}

impl MujocoEnv {
    /// The task's environment; `id` is what it reports (e.g. a D4RL dataset id of the task).
    pub fn new(task: Locomotion, id: &str) -> Result<Self> {
        route_mujoco_messages();
        let model = MjModel::from_xml_string(model_xml(task)).map_err(|e| EnvError::Simulator {
            env: id.to_string(),
            cause: e.to_string(),
        })?;
        let model = Arc::new(model);
        let dt = model.opt().timestep * task.frame_skip() as f64;
        let data = MjData::new(model);
        let (nq, nv) = task.state_dims();
        if data.qpos().len() != nq || data.qvel().len() != nv || data.ctrl().len() != task.act_dim()
        {
            return Err(EnvError::Simulator {
                env: id.to_string(),
                cause: format!(
                    "{} has nq {}, nv {}, nu {}; expected {nq}, {nv}, {}",
                    task.model_file(),
                    data.qpos().len(),
                    data.qvel().len(),
                    data.ctrl().len(),
                    task.act_dim()
                ),
            });
        }
        let (od, ad) = (task.obs_dim(), task.act_dim());
        Ok(MujocoEnv {
            task,
            id: id.to_string(),
            init_qpos: data.qpos().to_vec(),
            init_qvel: data.qvel().to_vec(),
            data,
            dt,
            obs_space: BoxSpace::new(vec![f32::NEG_INFINITY; od], vec![f32::INFINITY; od]),
            act_space: BoxSpace::new(vec![-1.0; ad], vec![1.0; ad]),
            rng: ChaCha8Rng::seed_from_u64(0),
            t: 0,
            ready: false,
        })
    }

    pub fn task(&self) -> Locomotion {
        self.task
    }

    /// Control period: the model's timestep × frame skip.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    fn observe(&self) -> Vec<f32> {
        self.task.observation(self.data.qpos(), self.data.qvel())
    }
}

/// Gymnasium's and D4RL's `set_state`: qpos, qvel, then `mj_forward`.
pub(crate) fn write_state(data: &mut MjData<Arc<MjModel>>, qpos: &[f64], qvel: &[f64]) {
    data.qpos_mut().copy_from_slice(qpos);
    data.qvel_mut().copy_from_slice(qvel);
    data.forward();
}

/// qpos ++ qvel.
pub(crate) fn read_state(data: &MjData<Arc<MjModel>>) -> Vec<f64> {
    data.qpos().iter().chain(data.qvel()).copied().collect()
}

impl Env for MujocoEnv {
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
        self.task.max_episode_steps()
    }

    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        self.data.reset();
        let (scale, vel_noise) = self.task.reset_noise();
        let qpos: Vec<f64> = self
            .init_qpos
            .iter()
            .map(|q| q + self.rng.random_range(-scale..scale))
            .collect();
        let qvel: Vec<f64> = self
            .init_qvel
            .iter()
            .map(|v| {
                v + match vel_noise {
                    VelocityNoise::Uniform => self.rng.random_range(-scale..scale),
                    VelocityNoise::Gaussian => {
                        let n: f64 = StandardNormal.sample(&mut self.rng);
                        scale * n
                    }
                }
            })
            .collect();
        write_state(&mut self.data, &qpos, &qvel);
        self.t = 0;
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
        let x_before = self.data.qpos()[0];
        for (c, &v) in self.data.ctrl_mut().iter_mut().zip(&a) {
            *c = v as f64;
        }
        for _ in 0..self.task.frame_skip() {
            self.data.step();
        }
        let x_after = self.data.qpos()[0];
        let ctrl_cost =
            self.task.ctrl_cost_weight() * a.iter().map(|&v| (v as f64).powi(2)).sum::<f64>();
        let reward = (x_after - x_before) / self.dt + self.task.healthy_reward() - ctrl_cost;
        let terminated = !self
            .task
            .is_healthy_state(self.data.qpos(), self.data.qvel());
        self.t += 1;
        let truncated = !terminated && self.t >= self.max_episode_steps();
        if terminated || truncated {
            self.ready = false;
        }
        Ok(Step {
            observation: self.observe(),
            reward: reward as f32,
            terminated,
            truncated,
        })
    }

    fn state(&self) -> Vec<f64> {
        self.data
            .qpos()
            .iter()
            .chain(self.data.qvel())
            .copied()
            .collect()
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        let (nq, nv) = self.task.state_dims();
        check_state(&self.id, state, nq + nv)?;
        write_state(&mut self.data, &state[..nq], &state[nq..]);
        self.ready = true;
        Ok(())
    }

    fn state_of_observation(&self, obs: &[f32]) -> Option<Vec<f64>> {
        self.task.state_of_observation(obs)
    }

    fn termination(&self) -> Box<dyn Termination> {
        Box::new(LocomotionTermination(self.task))
    }
}
