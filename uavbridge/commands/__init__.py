"""CLI sub-commands of the core package (eval, plot, bench)."""
