"""2D laser scan matching for planar lidars: scans, matchers (PSM, lines, ICP), fusion, planar maps."""
