# Sourced by the lab scripts under docs/results: `set_vars SET` sets ds (dataset path), fmt, split (empty for
# none) and base (the map name's prefix under WORK/maps) of a development set, from the repository root.
set_vars() {
  local D=../shared/data
  case $1 in
    synroom) ds=out/synroom/synthetic.txt; fmt=list; split=""; base=synthetic-all;;
    templering) ds=$D/middlebury-templering/imloc.list; fmt=list; split=""; base=middlebury-templering-all;;
    castle) ds=$D/strecha-castle-p30/imloc.list; fmt=list; split=""; base=strecha-castle-p30-all;;
    mic) ds=$D/nerf-synthetic-mic/imloc.list; fmt=list; split=""; base=nerf-synthetic-mic-all;;
    7s) ds=$D/7scenes-redkitchen; fmt=7scenes; split=s25; base=7scenes-redkitchen-s25;;
    *) echo "unknown set $1 (synroom|templering|castle|mic|7s)" >&2; return 2;;
  esac
}
