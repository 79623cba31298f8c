"""Where observations and poses come from: procedural houses, the Open3D renderer, navigation,
actions, guided tours, VO pair datasets and real TUM RGB-D sequences, and user meshes."""
