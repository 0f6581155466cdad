"""The job on Ray: Ray started or joined, the actors placed, made, polled and stopped, Ray Serve. Nothing outside this room (and sweeps) imports ray."""
