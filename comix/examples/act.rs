//! Load a trained policy from `policy.safetensors` and play greedy episodes with it, without
//! the trainer: `cargo run --release -p comix --example act -- runs/switch/policy.safetensors`.
//! With the same episodes and seed it prints what `comix eval --checkpoint runs/switch` does.

use comix::env::{MultiAgentEnv, make_env};
use comix::model::Policy;
use comix::play::{GreedyPolicy, Outputs, play};
use safetensors::SafeTensors;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .ok_or("usage: act PATH/policy.safetensors [EPISODES] [SEED]")?;
    let bytes = std::fs::read(path)?;

    // Any safetensors reader sees named f32 tensors; the metadata says what they are.
    let file = SafeTensors::deserialize(&bytes)?;
    println!("{path}: {} tensors", file.names().len());

    // The run's config (in the metadata) rebuilds the agents; the tensors fill them.
    let (cfg, policy) = Policy::from_safetensors(&bytes)?;
    let episodes: usize = args.get(2).map_or(Ok(100), |s| s.parse())?;
    let default_seed = cfg.seed.wrapping_add(cfg.eval.seed_offset); // the run's evaluation seed
    let seed: u64 = args.get(3).map_or(Ok(default_seed), |s| s.parse())?;

    // Greedy acting: argmax Q with the Coordinator's argmax listening, one env at a time.
    let mut env = make_env(&cfg.env, seed);
    let info = env.info();
    let mut agents = GreedyPolicy::new(&policy, &cfg.eval, info.n_agents, info.n_actions, seed);
    let s = play(&mut env, &mut agents, episodes, seed, Outputs::default())?;

    println!("{}: {episodes} episodes, env seed {seed}", cfg.name);
    println!(
        "  team return   {:.3} ± {:.3}",
        s.mean_team_return, s.std_team_return
    );
    if let Some(rate) = s.success_rate {
        println!("  all home      {:.1} %", 100.0 * rate);
    }
    if let Some(c) = s.mean_captures {
        println!("  captures      {c:.3}");
    }
    Ok(())
}
