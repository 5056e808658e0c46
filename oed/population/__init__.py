"""Virtual subjects: drawing a population and the samples of a study's prior."""
