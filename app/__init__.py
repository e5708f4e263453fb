"""The tracktune application: config, CLI and the viser dashboard, composing `solvers` and `paths`."""
