"""tail-demos: LIBERO-layout demonstrations generated with the scripted expert (`generate`,
one task's work in `task`, resumable progress in `work`), their reports and inspection."""
