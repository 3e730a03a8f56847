//! A pendulum and a PD controller with gravity compensation, as kinds of
//! node that lagnet runs like its own: in processes over iceoryx2 with the
//! network's delays in between, or in one deterministic process (`sim`),
//! recorded, plotted and checked.
//!
//! - [`pendulum`]: a new plant model (a damped pendulum, written as a
//!   lagnet `LagrangianModel` and stepped by lagnet's RK4) and the plant
//!   kind around it (`kind = "pendulum"`).
//! - [`pd_gravity`]: a PD law with gravity compensation behind the
//!   scattering transformation (`kind = "controller"`, `law =
//!   "pd-gravity"`), and the scenario's metrics.

pub mod pd_gravity;
pub mod pendulum;

use lagnet::Registry;

/// lagnet's kinds and this crate's.
pub fn registry() -> Registry {
    lagnet::kinds::builtin()
        .with(&pendulum::ENTRY)
        .with(&pd_gravity::ENTRY)
        .with_metrics(&pd_gravity::METRICS)
}
