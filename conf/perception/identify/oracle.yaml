# Identify: the scenario's active obstacle, named by the simulator (privileged).
identify: oracle
