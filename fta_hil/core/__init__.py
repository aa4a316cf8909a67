"""The paper as code: SO(3) maps, communication graphs, both protocols, the theory (which
result applies, the finite-time bound), metrics, and the paper's examples as named scenarios.

Pure numpy; nothing here knows about simulation engines, fleets or transports."""
