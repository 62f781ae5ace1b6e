# Sourced by scripts/demo.sh and scripts/experiment.sh: how an adaptation trains, by name.
#   rl         the paper's: PPO alone
#   kickstart  PPO plus a cross-entropy to the explorer teacher's action (it labels, never acts)
# adapt_set MODE VAR fills the array ADAPT_SET with the `transfer sweep` flags of MODE; an
# unknown MODE prints a one-line error naming VAR and the allowed modes, and exits 2.
adapt_set() {
  case "$1" in
    rl) ADAPT_SET=() ;;
    kickstart) ADAPT_SET=(--set ppo.kickstart_coef=1.0 --set ppo.teacher=explorer) ;;
    *) echo "$2=$1: unknown; allowed: kickstart, rl" >&2; exit 2 ;;
  esac
}
