use crate::cli::ConfigCommand;

pub(crate) fn run(cmd: ConfigCommand) -> anyhow::Result<()> {
    match cmd {
        ConfigCommand::Show { cfg } => {
            let config = crate::load_config(cfg.config.as_deref(), &cfg.set)?;
            print!("{}", config.to_toml());
            Ok(())
        }
    }
}
