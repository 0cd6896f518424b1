"""Navigation: from raw navdata to attitude, velocity and position estimates."""
