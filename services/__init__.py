"""The skyherd processes, the pure controller core, the headless simulation runner and the CLI."""
