"""Benchmarks: `dynshield bench <name>` runs `dynshield_ros.cli.bench.<name>.main(argv)`; last line one JSON object."""
