"""The ViewBridge model: ground BEV encoder with Surface Model, satellite BEV, SimRefiner, pose."""
