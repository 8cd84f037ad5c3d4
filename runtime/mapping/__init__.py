"""Building, calibrating and caching maps (pipeline steps above the pose stage)."""
