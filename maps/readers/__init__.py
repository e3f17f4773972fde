"""Dataset readers: 7-Scenes, COLMAP, kapture, Cambridge Landmarks, plain list."""
