"""The jobs a command runs: training, adaptation, sweeps, evaluation, backbone fitting, shipping, export and plot."""
