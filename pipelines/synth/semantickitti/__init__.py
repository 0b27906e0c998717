"""The synthetic world in the SemanticKITTI layout: the rig (HDL-64E and image_2), its lidar, the world
seen with SemanticKITTI raw ids, the SSC labels, the writer, summary and figures."""
