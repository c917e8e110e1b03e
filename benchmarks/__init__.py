"""Speed and memory benchmarks; each writes its results as JSON under benchmarks/results/."""
