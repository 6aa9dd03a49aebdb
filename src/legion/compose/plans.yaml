# The plan library: long-horizon commands and the subtasks that carry them out.
#
#   PLAN-NAME:
#     scene: a scene (`legion compose --list-scenes`)
#     description: one line for people
#     phrases: [how people say the command, ...]   # matched with the sentence encoder
#     order: any | strict          # any: every order allowed by `after`; strict: as listed
#     subtasks:
#       - task-name                # a subtask of the scene, e.g. push
#       - task: drawer-close       # or a mapping:
#         after: [drawer-open]     #   ids of steps that must come before (default: none)
#         instruction: "..."       #   what the agent is told (default: the task's
#                                  #   canonical description, the one agents train with)
#         id: close-drawer         #   step id (default: the task name)
#
# The listed order must satisfy every `after`; it is the `--order given` order.
# A user file in the same format adds or replaces plans: `legion compose --plans FILE`.

clean-the-table:
  scene: table
  description: >-
    Seven subtasks in any order: push the puck to its spot, open and then close the drawer,
    close the window, press the button, turn the faucet on and unplug the peg.
  phrases:
    - clean the table
    - clean up the table
    - tidy up the table
    - tidy the table
    - clear the table
    - clear up the table
    - put the table in order
    - put everything on the table away
    - wipe the table
  order: any
  subtasks:
    - push
    - drawer-open
    - task: drawer-close
      after: [drawer-open]
    - window-close
    - button-press-topdown
    - faucet-open
    - peg-unplug-side

make-the-coffee:
  scene: coffee
  description: >-
    Push the mug under the coffee machine's spout, press the button, then pull the mug
    out; only in this order.
  phrases:
    - make the coffee
    - make a coffee
    - make me a coffee
    - make me a cup of coffee
    - brew a coffee
    - brew some coffee
    - prepare a coffee
    - get me a coffee
    - make an espresso
    - a cup of coffee, please
  order: strict
  subtasks:
    - coffee-push
    - coffee-button
    - coffee-pull
