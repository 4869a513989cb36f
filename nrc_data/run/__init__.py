"""Running jobs: executors (local processes, Ray), output locks, atomic files."""
