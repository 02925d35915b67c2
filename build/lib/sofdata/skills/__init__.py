"""Stage 1: the FSQ skill tokenizer over flow segments."""
