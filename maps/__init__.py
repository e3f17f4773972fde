"""imloc.maps: the map. Container, codecs, presets and byte budgets, the builder, dataset readers;
`imloc.maps.depth` estimates map depth from RGB by matching (a build step: it uses the runtime matcher)."""
