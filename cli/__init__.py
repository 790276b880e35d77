"""The `sft` command line (installed as the `sft_cli` package): one module per command, each thin."""
