"""The capture pipeline (``facerig prepare``): video -> landmarks -> registration and tracking -> UV
textures -> region datasets.  Paper §4, adapted for one camera, with the multi-view path kept."""
