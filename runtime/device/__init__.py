"""Luxonis OAK cameras (depthai), live localization and recording."""
