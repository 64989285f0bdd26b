"""State estimation: what a follower knows of the vehicles around it, and how well."""
