use clap::Parser;

fn main() {
    let cli = resflow::cli::Cli::parse();
    if let Err(e) = resflow::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
