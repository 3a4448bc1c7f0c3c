//! The agents, one file each, as their papers write them: [`merl`] (MERL, and DrQ-v2 and
//! DDPG-state through its switches), [`sac`] (SAC-state, CoRAL's ProprioSAC), [`coral`]
//! (CoRAL's representation and its model-free SAC) and [`coral_imagination`] (CoRAL's
//! model-based behaviour). Each implements [`crate::agent::Agent`] over [`crate::core`].

pub mod coral;
pub mod coral_imagination;
pub mod merl;
pub mod sac;

/// Helpers the agents' unit tests share.
#[cfg(test)]
pub(crate) mod test_support {
    use std::collections::HashMap;

    use tch::Tensor;
    use tch::nn::VarStore;

    /// A detached copy of every variable of `vs`, by name.
    pub(crate) fn snapshot(vs: &VarStore) -> HashMap<String, Tensor> {
        vs.variables()
            .into_iter()
            .map(|(k, v)| (k, v.detach().copy()))
            .collect()
    }

    /// The sorted names of the variables of `vs` that differ from `before`.
    pub(crate) fn changed(before: &HashMap<String, Tensor>, vs: &VarStore) -> Vec<String> {
        let mut names: Vec<String> = vs
            .variables()
            .into_iter()
            .filter(|(k, v)| !v.equal(&before[k]))
            .map(|(k, _)| k)
            .collect();
        names.sort();
        names
    }
}
