"""Pure numpy controller core: no I/O, no clocks, no logging."""
