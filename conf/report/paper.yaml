# Stage `report`: collects every chapter's tables and figures (DESIGN.md results contract).
sections: []          # empty: every stage that has a report section
paper: ${paper}       # the dissertation's numbers, printed beside ours
