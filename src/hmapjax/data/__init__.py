"""What the stages train on: object windows, patches, heatmap targets and merges, crops and
crop pools, CorrNet correspondence sets, simulated and cached merged heatmaps. The BOP
format is hmapjax.bop; making datasets, hmapjax.synth."""
