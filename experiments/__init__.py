"""Programs users run: trial protocols, benchmarks and reports."""
