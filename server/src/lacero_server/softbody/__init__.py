"""The soft body: particle decomposition, coupled particle dynamics and tools, and the particle map through tears."""
