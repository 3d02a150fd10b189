//! The closed-loop evaluation on MuJoCo: the plant, the controller and a planner stepped in
//! lockstep in one thread through the library code the processes run (`closed_loop`), the
//! planners compared (`planners`: the QPNet, the bi-level expert online, a fixed cost), the
//! episodes (`episodes`), whether their goals can be held at all (`reachable`), how each
//! is judged (`judge`), their figures (`figures`), `vocam eval` (`eval`) and the
//! closed-loop data aggregation `vocam dagger` (`aggregate`).

pub mod aggregate;
pub mod closed_loop;
pub mod episodes;
pub mod eval;
pub mod figures;
mod ik;
pub mod judge;
pub mod planners;
pub mod reachable;
pub mod results;
