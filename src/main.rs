use clap::Parser;

fn main() {
    // keep freed activations in the heap: training re-allocates them every step
    resflow::tensor::memory::keep_freed_memory();
    let cli = resflow::cli::Cli::parse();
    if let Err(e) = resflow::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
