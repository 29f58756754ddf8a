"""From M2020-format sols to the features dataset the decoder trains on (docs/dataset.md)."""

# The features the main job makes and the full sweep reads, chosen on calib numbers (docs/encoders.md,
# "Which default"): the texture bank with the stereo geometry channels appended. Here, in the package's
# light first module, so that `launch.py default --help` need not import the builder.
DEFAULT_ENCODER, DEFAULT_GEOMETRY = "texture", "geom-v1"
