"""Policy files and the greedy policy that runs one."""
