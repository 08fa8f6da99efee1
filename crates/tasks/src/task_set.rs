//! The tasks one model trains on: a single system's, or several for one joint policy
//! (`llmctrl run --system all --joint`). Training looks each record's task up by the record's
//! `system`, so one loop serves both.

use rand::rngs::Xoshiro256PlusPlus;
use rand::seq::SliceRandom;
use rand::SeedableRng;

use crate::error::TaskError;
use crate::task::Task;

/// Where a training stage finds the task of each example.
pub trait Tasks {
    /// The task of `system` (a record's or corpus example's `system`).
    fn task_of(&self, system: &str) -> Result<&Task, TaskError>;
    /// Every task, in the run's order.
    fn all(&self) -> Vec<&Task>;
}

/// One system's run: every example must be of its system.
impl Tasks for Task {
    fn task_of(&self, system: &str) -> Result<&Task, TaskError> {
        if system == self.name() {
            Ok(self)
        } else {
            Err(TaskError::ForeignSystem {
                system: system.to_string(),
                expected: self.name().to_string(),
            })
        }
    }

    fn all(&self) -> Vec<&Task> {
        vec![self]
    }
}

/// Several systems, one policy.
pub struct JointTasks {
    tasks: Vec<Task>,
}

impl JointTasks {
    /// The joint task of `tasks`: at least one, no system twice.
    pub fn new(tasks: Vec<Task>) -> Result<Self, TaskError> {
        if tasks.is_empty() {
            return Err(TaskError::NoSystems);
        }
        for (i, t) in tasks.iter().enumerate() {
            if tasks[..i].iter().any(|u| u.name() == t.name()) {
                return Err(TaskError::DuplicateSystem(t.name().to_string()));
            }
        }
        Ok(Self { tasks })
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.tasks.iter().map(|t| t.name()).collect()
    }
}

impl Tasks for JointTasks {
    fn task_of(&self, system: &str) -> Result<&Task, TaskError> {
        self.tasks
            .iter()
            .find(|t| t.name() == system)
            .ok_or_else(|| TaskError::ForeignSystem {
                system: system.to_string(),
                expected: self.names().join(", "),
            })
    }

    fn all(&self) -> Vec<&Task> {
        self.tasks.iter().collect()
    }
}

/// The union of per-system lists, one from each in turn while any is left: the order the
/// joint run's eval checks read, so their first n answers cover every system.
pub fn interleave<T>(lists: Vec<Vec<T>>) -> Vec<T> {
    let mut iters: Vec<_> = lists.into_iter().map(|l| l.into_iter()).collect();
    let mut out = Vec::new();
    loop {
        let before = out.len();
        for it in iters.iter_mut() {
            out.extend(it.next());
        }
        if out.len() == before {
            return out;
        }
    }
}

/// The union of per-system lists in a seeded random order: the joint corpus's order. A
/// fixed turn would tie each system to the corpus's every-k-th forms (user prompt alone,
/// long reasoning), which go by index.
pub fn shuffled_union<T>(lists: Vec<Vec<T>>, seed: u64) -> Vec<T> {
    let mut all: Vec<T> = lists.into_iter().flatten().collect();
    all.shuffle(&mut Xoshiro256PlusPlus::seed_from_u64(seed));
    all
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_single_task_refuses_another_systems_record() {
        let t = Task::new("double_integrator").unwrap();
        assert!(t.task_of("double_integrator").is_ok());
        let e = t.task_of("van_der_pol").err().unwrap().to_string();
        assert!(
            e.contains("van_der_pol") && e.contains("double_integrator"),
            "{e}"
        );
    }

    #[test]
    fn joint_tasks_find_each_system_and_refuse_duplicates() {
        let j = JointTasks::new(vec![
            Task::new("double_integrator").unwrap(),
            Task::new("detumbling").unwrap(),
        ])
        .unwrap();
        assert_eq!(j.task_of("detumbling").unwrap().name(), "detumbling");
        assert_eq!(j.all().len(), 2);
        assert!(j.task_of("orbit_raising").is_err());
        let dup = JointTasks::new(vec![
            Task::new("van_der_pol").unwrap(),
            Task::new("van_der_pol").unwrap(),
        ]);
        assert!(matches!(dup.err(), Some(TaskError::DuplicateSystem(_))));
        assert!(JointTasks::new(Vec::new()).is_err());
    }

    #[test]
    fn interleave_takes_one_from_each_in_turn() {
        let v = interleave(vec![vec![1, 2, 3], vec![10], vec![20, 21]]);
        assert_eq!(v, vec![1, 10, 20, 2, 21, 3]);
        assert!(interleave::<u8>(Vec::new()).is_empty());
    }

    #[test]
    fn shuffled_union_keeps_every_item_and_follows_its_seed() {
        let lists = || vec![(0..50).collect::<Vec<u32>>(), (100..150).collect()];
        let a = shuffled_union(lists(), 7);
        let mut sorted = a.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, lists().concat());
        assert_eq!(a, shuffled_union(lists(), 7));
        assert_ne!(a, shuffled_union(lists(), 8));
        assert_ne!(a, lists().concat());
    }
}
