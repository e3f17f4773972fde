"""imloc.core: what every layer may import: errors, camera geometry, strict configs, the process-pool policy,
atomic writes, JSON output. Standard library and numpy only."""
