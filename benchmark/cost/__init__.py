"""What a training script costs, and the checks that a change made for speed computes and learns the same."""
