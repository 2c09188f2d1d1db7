"""Making datasets: procedural and imported meshes (:mod:`.objects`), the z-buffer renderer
(:mod:`.render`), backgrounds, scenes written in BOP format (:mod:`.scenes`) and the dataset
presets (:mod:`.presets`). Reads and writes through :mod:`hmapjax.bop`; knows nothing of the
stages."""
