//! The thesis's baselines (§4.1, §4.3; docs/design.md "Baselines"), on the same environments
//! and observations as CoMix. [`ic3net`]: the network and loss of IC3Net (gated
//! communication, on-policy REINFORCE); [`ic3net_train`]: its on-policy loop (whole episodes,
//! one RMSprop step each batch). [`atoc_groups`]: ATOC's group formation (initiators and their
//! collaborators); [`atoc_channel`]: its BiLSTM channel over a group's thoughts and the attention
//! unit's labels; [`atoc`]: the network around them (thought, attention unit, Q head);
//! [`atoc_act`]: its acting step (training's and evaluation's); [`atoc_replay`]: its chunks
//! with the groups they were acted with; [`atoc_train`]: its off-policy loop (E envs acted in,
//! double-Q updates, the attention unit's labels, and the exchange that lets an actor's agents
//! announce their thoughts over the bus, docs/design.md "ATOC through the cluster").

pub mod atoc;
pub mod atoc_act;
pub mod atoc_channel;
pub mod atoc_groups;
pub mod atoc_replay;
pub mod atoc_train;
pub mod ic3net;
pub mod ic3net_train;
